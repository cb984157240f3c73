"""Multiresolution grid features (instant-ngp style) with trilinear interpolation in plain torch.

Coarse levels are dense grids, fine levels a hashed table; the hash is linear (no XOR) so it
exports to ONNX and so all eight corners follow from one base index. It must never use
`F.embedding` or `grid_sample` (both measured slower than a flat gather on the target CPU).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

# Large primes (below 2**31) for the linear spatial hash; the x axis keeps stride 1 so neighbouring
# cells along x stay neighbours in memory, as instant-ngp does.
_PRIMES = (1, 2654435761, 805459861)


@dataclass(frozen=True)
class GridLevel:
    """One level: `resolution` cells per axis, stored densely or in a hashed table of `size` rows."""

    resolution: int
    size: int
    dense: bool
    offset: int


def plan_levels(levels: int, base_resolution: int, max_resolution: int, log2_table_size: int) -> list[GridLevel]:
    """Resolutions grow geometrically from base to max; a level is dense while its vertices fit the table."""
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    if base_resolution < 1 or max_resolution < base_resolution:
        raise ValueError(f"need 1 <= base_resolution <= max_resolution, got {base_resolution}, {max_resolution}")
    table = 2**log2_table_size
    growth = math.exp((math.log(max_resolution) - math.log(base_resolution)) / max(levels - 1, 1))
    out: list[GridLevel] = []
    offset = 0
    for level in range(levels):
        res = int(math.floor(base_resolution * growth**level + 1e-6))
        verts = (res + 1) ** 3
        dense = verts <= table
        size = verts if dense else table
        out.append(GridLevel(res, size, dense, offset))
        offset += size
    return out


class HashGridEncoding(nn.Module):
    """Maps points in the unit cube [0, 1]^3 to `levels * features_per_level` features.

    Every level's table lives in one flat parameter so a batch needs a single gather; the
    backward of that gather is one `index_add_`, the cheapest scatter torch has on CPU.
    """

    def __init__(
        self,
        levels: int = 16,
        features_per_level: int = 2,
        log2_table_size: int = 19,
        base_resolution: int = 16,
        max_resolution: int = 1024,
        init_scale: float = 1e-4,
    ) -> None:
        super().__init__()
        self.levels = plan_levels(levels, base_resolution, max_resolution, log2_table_size)
        self.features_per_level = features_per_level
        self.n_output_dims = levels * features_per_level
        total = self.levels[-1].offset + self.levels[-1].size
        self.table = nn.Parameter(torch.empty(total, features_per_level).uniform_(-init_scale, init_scale))

        self.mask = 2**log2_table_size - 1
        strides, corner_offsets, offsets = [], [], []
        for lv in self.levels:
            v = lv.resolution + 1
            # Dense levels index exactly (x + v*y + v*v*z < size <= table), so the same `& mask`
            # that wraps a hashed level is a no-op there and every level shares one code path.
            stride = (1, v, v * v) if lv.dense else tuple(p & self.mask for p in _PRIMES)
            strides.append(stride)
            corner_offsets.append(
                [dx * stride[0] + dy * stride[1] + dz * stride[2] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]
            )
            offsets.append(lv.offset)
        # int32 halves the memory traffic of the index arithmetic, which dominates on CPU; sums
        # that overflow wrap modulo 2**32, which leaves the low bits (all that `& mask` keeps) exact.
        self.register_buffer("resolutions", torch.tensor([float(lv.resolution) for lv in self.levels]), persistent=False)
        self.register_buffer("strides", torch.tensor(strides, dtype=torch.int32), persistent=False)
        self.register_buffer("corner_offsets", torch.tensor(corner_offsets, dtype=torch.int32), persistent=False)
        self.register_buffer("level_offsets", torch.tensor(offsets, dtype=torch.int32).view(1, -1, 1), persistent=False)

    def corner_indices_and_weights(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Flat table rows (N, L, 8) int32 and trilinear weights (N, L, 8) around each point.

        Corner order is (dx, dy, dz) in binary with dz fastest, matching `corner_offsets`.
        """
        n_levels = len(self.levels)
        # Clamp just inside the cube so the +1 corner of the last cell is still a stored vertex.
        x = x.clamp(0.0, 1.0 - 1e-6)
        pos = x.unsqueeze(1) * self.resolutions.view(1, n_levels, 1)  # (N, L, 3)
        cell = pos.to(torch.int32)  # truncation is floor for pos >= 0
        frac = pos - cell
        base = (cell * self.strides).sum(-1, dtype=torch.int32)  # (N, L)
        idx = ((base.unsqueeze(-1) + self.corner_offsets) & self.mask) + self.level_offsets  # (N, L, 8)
        w = torch.stack([1.0 - frac, frac], -1)  # (N, L, 3, 2)
        wxy = w[:, :, 0, :, None] * w[:, :, 1, None, :]  # (N, L, 2, 2)
        wxyz = wxy.reshape(-1, n_levels, 4, 1) * w[:, :, 2, None, :]  # (N, L, 4, 2)
        return idx, wxyz.reshape(-1, n_levels, 8)

    def corner_rows(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The same rows and weights as `corner_indices_and_weights`, corner-major: (8, N * L) each,
        row k * N * L + n * L + l = corner k of point n at level l. Every elementwise op then runs
        over a contiguous N * L block instead of broadcasting along the short last axes, which is
        4x cheaper on CPU; indices and weights are bitwise those of the point-major layout."""
        n, n_levels = x.shape[0], len(self.levels)
        x = x.clamp(0.0, 1.0 - 1e-6)
        pos = x.t().unsqueeze(-1) * self.resolutions  # (3, N, L)
        cell = pos.to(torch.int32)
        frac = pos - cell
        s = self.strides
        base = cell[0] * s[:, 0] + cell[1] * s[:, 1] + cell[2] * s[:, 2]  # (N, L), wraps as the sum does
        offsets = self.corner_offsets.t().reshape(8, 1, n_levels)
        idx = ((base + offsets) & self.mask) + self.level_offsets.view(n_levels)  # (8, N, L)
        w = torch.stack([1.0 - frac, frac], 1)  # (3 axes, 2 sides, N, L)
        wxy = w[0].unsqueeze(1) * w[1].unsqueeze(0)  # (2, 2, N, L): (x * y) first, as the other layout
        wxyz = wxy.reshape(4, 1, n, n_levels) * w[2].unsqueeze(0)  # (4, 2, N, L)
        return idx.reshape(8, n * n_levels), wxyz.reshape(8, n * n_levels)

    def forward(self, x: Tensor) -> Tensor:
        """x: (N, 3) in [0, 1]^3 -> (N, levels * features_per_level)."""
        if x.ndim != 2 or x.shape[-1] != 3:
            raise ValueError(f"expected points of shape (N, 3), got {tuple(x.shape)}")
        if _exporting():
            # Plain ops an ONNX exporter can trace (the graphs' layout, point-major).
            with torch.no_grad():
                idx, w = self.corner_indices_and_weights(x.detach())
            return _interpolate(self.table, idx, w)
        with torch.no_grad():
            idx, w = self.corner_rows(x.detach())
        if torch.is_grad_enabled() and self.table.requires_grad:
            return _InterpolateGather.apply(self.table, idx, w, len(self.levels))
        return _interpolate_corners(self.table, idx, w, len(self.levels))


def _exporting() -> bool:
    """True while torch.onnx (either exporter), torch.jit or torch.compile traces the module."""
    return torch.jit.is_tracing() or torch.onnx.is_in_onnx_export() or torch.compiler.is_compiling()


def _interpolate(table: Tensor, idx: Tensor, w: Tensor) -> Tensor:
    """Point-major rows and weights (N, L, 8) -> (N, L * F), in ops every exporter knows."""
    n, n_levels, _ = idx.shape
    f = table.shape[1]
    feats = table.index_select(0, idx.reshape(-1)).view(n, n_levels, 8, f)
    return (feats * w.unsqueeze(-1)).sum(2).reshape(n, n_levels * f)


def _pairs(table: Tensor) -> Tensor | None:
    """Two features a row as one complex64 element (a view, no copy), or None for other tables:
    a gather or index_add of single 8-byte elements is 2-4x cheaper on CPU than one of 2-float
    rows, and complex addition adds the two floats exactly as float addition does."""
    if table.dtype != torch.float32 or table.shape[1] != 2 or not table.is_contiguous() or table.storage_offset() % 2:
        return None
    return torch.view_as_complex(table)


def _interpolate_corners(table: Tensor, idx: Tensor, w: Tensor, n_levels: int) -> Tensor:
    """Corner-major rows and weights (8, N * L) -> (N, L * F): the sum of the eight corners."""
    f = table.shape[1]
    m = idx.shape[1]
    pairs = _pairs(table)
    if pairs is not None:
        # (8, M) complex times (8, M) real, summed over the corners: each float of the pair is
        # multiplied and added as in the real layout below (the same bits), without the real
        # layout's broadcast along a last axis of 2, which costs ~40 % more.
        feats = pairs.index_select(0, idx.reshape(-1)).view(8, m)
        return torch.view_as_real((feats * w).sum(0)).view(m // n_levels, n_levels * f)
    feats = table.index_select(0, idx.reshape(-1)).view(8, m, f)
    return (feats * w.unsqueeze(-1)).sum(0).view(m // n_levels, n_levels * f)


class _InterpolateGather(torch.autograd.Function):
    """sum_corners w * table[idx], with a backward that is a single index_add_ into the table.

    Points get no gradient (the fast field never needs d features / d position), which is what lets
    the backward skip the weights' derivative entirely.
    """

    @staticmethod
    def forward(ctx: Any, table: Tensor, idx: Tensor, w: Tensor, n_levels: int) -> Tensor:
        out = _interpolate_corners(table, idx, w, n_levels)
        ctx.save_for_backward(idx, w)
        ctx.table_shape = table.shape
        return out

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor, None, None, None]:
        idx, w = ctx.saved_tensors
        f = ctx.table_shape[1]
        m = idx.shape[1]
        g = grad_out.contiguous().view(m, f)
        grad = torch.zeros(ctx.table_shape, dtype=grad_out.dtype, device=grad_out.device)
        pairs = _pairs(grad)
        if pairs is not None:
            # (8, M) real times (M,) complex: each float of the pair times its corner's weight.
            g = g if g.storage_offset() % 2 == 0 else g.clone()  # a complex view needs an even offset
            pairs.index_add_(0, idx.reshape(-1), (w * torch.view_as_complex(g)).reshape(-1))
        else:
            grad.index_add_(0, idx.reshape(-1), (w.unsqueeze(-1) * g).reshape(-1, f))
        return grad, None, None, None
