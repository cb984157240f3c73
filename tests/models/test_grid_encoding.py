"""The hash grid's fast formulation (corner-major rows, pairs of features gathered and scattered as
one complex element) against the plain-ops reference it replaced: the same rows and weights bit for
bit, the same features and the same table gradient (autograd through `_interpolate`) to float
rounding, on dense and hashed levels, at random points, on cell edges and on the cube's faces."""

from __future__ import annotations

import warnings

import pytest
import torch

from radiance.field_components.grid_encoding import HashGridEncoding, _interpolate


def _encoding(features: int = 2) -> HashGridEncoding:
    torch.manual_seed(0)
    enc = HashGridEncoding(levels=6, features_per_level=features, log2_table_size=12, base_resolution=4,
                           max_resolution=96, init_scale=1.0)
    assert any(lv.dense for lv in enc.levels) and any(not lv.dense for lv in enc.levels)
    return enc


def _points(enc: HashGridEncoding) -> torch.Tensor:
    """Random points, points on every level's cell edges and vertices, on the cube's faces and
    corners, and a few outside it (clamped onto the faces)."""
    g = torch.Generator().manual_seed(1)
    parts = [torch.rand(500, 3, generator=g)]
    for lv in enc.levels:
        cells = torch.randint(0, lv.resolution + 1, (40, 3), generator=g).float() / lv.resolution
        edge = torch.rand(40, 3, generator=g)
        edge[:, :2] = cells[:, :2]  # on an edge along z
        parts += [cells, edge]
    faces = torch.rand(60, 3, generator=g)
    faces[torch.arange(60), torch.arange(60) % 3] = (torch.arange(60) % 2).float()
    corners = torch.tensor([[i, j, k] for i in (0.0, 1.0) for j in (0.0, 1.0) for k in (0.0, 1.0)])
    outside = torch.tensor([[-0.2, 0.5, 0.5], [0.5, 1.3, 0.5], [1.0 + 1e-7, -1e-7, 0.25]])
    return torch.cat(parts + [faces, corners, outside])


def _reference(enc: HashGridEncoding, x: torch.Tensor) -> torch.Tensor:
    idx, w = enc.corner_indices_and_weights(x)
    return _interpolate(enc.table, idx, w)


def test_corner_major_rows_and_weights_are_the_point_major_ones_bit_for_bit() -> None:
    enc = _encoding()
    x = _points(enc)
    idx_p, w_p = enc.corner_indices_and_weights(x)
    idx_c, w_c = enc.corner_rows(x)
    n, n_levels = x.shape[0], len(enc.levels)
    assert idx_c.shape == w_c.shape == (8, n * n_levels) and idx_c.dtype == torch.int32
    assert torch.equal(idx_c, idx_p.permute(2, 0, 1).reshape(8, -1))
    assert torch.equal(w_c, w_p.permute(2, 0, 1).reshape(8, -1))
    assert int(idx_c.min()) >= 0 and int(idx_c.max()) < enc.table.shape[0]
    assert torch.allclose(w_c.sum(0), torch.ones(n * n_levels), atol=1e-6)


@pytest.mark.parametrize("features", [2, 1, 4])
def test_features_match_the_plain_ops_reference(features: int) -> None:
    enc = _encoding(features)
    x = _points(enc)
    with torch.no_grad():
        ref = _reference(enc, x)
        plain = enc(x)  # no gradient wanted: the no-grad path
    trained = enc(x)  # the autograd function's forward
    scale = float(ref.abs().max())
    assert plain.shape == trained.shape == (x.shape[0], enc.n_output_dims)
    assert float((plain - ref).abs().max()) <= 1e-6 * scale
    assert float((trained.detach() - ref).abs().max()) <= 1e-6 * scale


@pytest.mark.parametrize("features", [2, 1, 4])
def test_table_gradient_matches_autograd_through_the_plain_ops(features: int) -> None:
    enc = _encoding(features)
    x = _points(enc)
    g = torch.randn(x.shape[0], enc.n_output_dims, generator=torch.Generator().manual_seed(2))
    (_reference(enc, x) * g).sum().backward()
    ref = enc.table.grad.clone()
    enc.table.grad = None
    # A non-contiguous upstream gradient, as a slice of a wider layer's input gives.
    wide = torch.cat([enc(x), torch.zeros(x.shape[0], 3)], -1)
    (wide[:, : enc.n_output_dims] * g).sum().backward()
    got = enc.table.grad
    assert got.shape == ref.shape and got.dtype == ref.dtype
    touched = ref.abs().sum(-1) > 0
    assert torch.equal(got.abs().sum(-1) > 0, touched)  # the same rows, no others
    assert float((got - ref).abs().max()) <= 1e-6 * float(ref.abs().max())


def test_the_traced_graph_keeps_the_plain_ops() -> None:
    # torch.jit.trace (what the ONNX exporter runs) must not see the complex views, which no
    # exporter supports; the traced module gives the reference's features.
    enc = _encoding().eval()
    x = _points(enc)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the shape check's and the deprecation's warnings
        traced = torch.jit.trace(enc, (torch.rand(16, 3),), check_trace=False)
        graph = str(traced.graph)
        assert "view_as_complex" not in graph and "index_select" in graph
        assert torch.allclose(traced(x), _reference(enc, x), atol=1e-6)


def test_an_empty_batch_and_an_upstream_gradient_at_an_odd_offset() -> None:
    enc = _encoding()
    out = enc(torch.rand(0, 3))
    out.sum().backward()
    assert out.shape == (0, enc.n_output_dims) and float(enc.table.grad.abs().sum()) == 0.0
    enc.table.grad = None
    # A contiguous gradient one float into its storage cannot be viewed as complex pairs as it is.
    x = _points(enc)[:50]
    g = torch.randn(1 + 50 * enc.n_output_dims)[1:].view(50, enc.n_output_dims)
    assert g.storage_offset() == 1 and g.is_contiguous()
    enc(x).backward(g)
    got = enc.table.grad.clone()
    enc.table.grad = None
    _reference(enc, x).backward(g)
    assert float((got - enc.table.grad).abs().max()) <= 1e-6 * float(enc.table.grad.abs().max())


def test_the_complex_sum_over_corners_is_the_real_one_bit_for_bit() -> None:
    """Two features a row gathered as one complex element and weighted as complex times real:
    the features are those of the same rows gathered as floats and weighted along their last
    axis, to the bit (with and without gradient, which take the two entry points)."""
    from radiance.field_components.grid_encoding import _interpolate_corners

    enc = _encoding(2)
    x = _points(enc)
    idx, w = enc.corner_rows(x)
    m, n_levels = idx.shape[1], len(enc.levels)
    rows = enc.table.detach().index_select(0, idx.reshape(-1)).view(8, m, 2)
    real = (rows * w.unsqueeze(-1)).sum(0).view(x.shape[0], n_levels * 2)
    with torch.no_grad():
        assert torch.equal(_interpolate_corners(enc.table, idx, w, n_levels), real)
        assert torch.equal(enc(x), real)
    assert torch.equal(enc(x).detach(), real)  # through _InterpolateGather
