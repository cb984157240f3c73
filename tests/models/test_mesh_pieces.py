"""`radiance mesh`: which connected pieces are the object (every piece with enough of the largest
one's surface, so a part the field leaves separate survives and fog floating in the box does not),
and the time each phase of the extraction takes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from radiance.cli import main
from radiance.errors import RadianceError
from radiance.mesh import Mesh, MeshOptions, keep_pieces, mesh_from_field
from radiance.scene import SceneBox

SCENE = SceneBox(aabb_min=(-1.0, -1.0, -1.0), aabb_max=(1.0, 1.0, 1.0), near=1.0, far=5.0)
# (centre, radius): the body, a separate part with ~14 % of its surface, and a speck with ~1.6 %.
BALLS = (((-0.4, 0.0, 0.0), 0.4), ((0.55, 0.0, 0.0), 0.15), ((0.5, 0.55, 0.55), 0.05))


class BallsField(nn.Module):
    """Density 200 inside each of BALLS (a logistic edge), 0 elsewhere; grey."""

    def density(self, points: Tensor) -> Tensor:
        sigma = torch.zeros(len(points))
        for centre, radius in BALLS:
            r = torch.linalg.norm(points - torch.tensor(centre), dim=-1)
            sigma = torch.maximum(sigma, 200.0 * torch.sigmoid((radius - r) / (1 / 80)))
        return sigma

    def query(self, points: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        return self.density(points), torch.full((len(points), 3), 0.5)


def _mesh(**kw):
    opts = replace(MeshOptions(resolution=64, threshold=100.0, hidden=1e6), **kw)
    return mesh_from_field(BallsField(), SCENE, opts, name="balls")


def _centres_kept(m) -> list[int]:
    """Which of BALLS have vertices on their surface in the mesh."""
    kept = []
    for i, (centre, radius) in enumerate(BALLS):
        r = np.linalg.norm(m.vertices - np.array(centre), axis=1)
        if (np.abs(r - radius) < 0.05).sum() > 20:
            kept.append(i)
    return kept


def test_a_separate_part_survives_and_a_speck_of_fog_does_not():
    every = _mesh(min_piece=0.005)
    assert every.info["pieces"] == every.info["pieces_kept"] == 3 and _centres_kept(every) == [0, 1, 2]
    # The default fraction, on the same marching-cubes surface: the part stays, the speck goes.
    v, f, count, kept = keep_pieces(every.vertices, every.faces, MeshOptions().min_piece)
    assert (count, kept) == (3, 2) and _centres_kept(Mesh(v, f, None)) == [0, 1]
    # The largest only, as before: the part goes too.
    v, f, _, kept = keep_pieces(every.vertices, every.faces, 1.0)
    assert kept == 1 and _centres_kept(Mesh(v, f, None)) == [0]
    assert Mesh(v, f, None).trimesh().is_watertight


def test_keep_pieces_measures_surface_area_not_faces():
    # A unit square in 2 triangles; two pieces of 4 triangles each (a small square, both sides)
    # with 0.005 of its area: more faces, less surface.
    big_v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    big_f = np.array([[0, 1, 2], [0, 2, 3]])
    small_v = np.concatenate([big_v * 0.05 + [5, 0, 0], big_v * 0.05 + [5, 0.05, 0]])
    small_f = np.concatenate([big_f, big_f + 4, big_f[:, ::-1], big_f[:, ::-1] + 4]) + 4
    v, f, count, kept = keep_pieces(np.concatenate([big_v, small_v]), np.concatenate([big_f, small_f]), 0.02)
    assert (count, kept) == (3, 1) and len(f) == 2 and v.max() == 1.0
    v, f, count, kept = keep_pieces(np.concatenate([big_v, small_v]), np.concatenate([big_f, small_f]), 0.002)
    assert kept == 3 and len(f) == 10 and f.max() == len(v) - 1


def test_the_default_keeps_the_part_and_times_each_phase_in_wall_and_cpu_seconds():
    m = _mesh()
    info = m.info
    assert (info["pieces"], info["pieces_kept"]) == (3, 2) and _centres_kept(m) == [0, 1] and info["watertight"]
    phases = ["grid", "levels", "marching_cubes", "cleanup", "flat_tops", "colours"]
    assert list(info["timing_s"]) == phases + ["total"] and list(info["cpu_s"]) == phases + ["total"]
    assert all(v >= 0 for v in info["timing_s"].values()) and info["cpu_s"]["total"] > 0
    assert info["timing_s"]["total"] == pytest.approx(sum(info["timing_s"][p] for p in phases), abs=0.01)


@pytest.mark.parametrize("value", [0.0, -0.1, 1.5, float("nan")])
def test_a_min_piece_outside_0_to_1_is_refused_by_name(value):
    with pytest.raises(RadianceError, match=rf"--min-piece must be a fraction .* got {value}"):
        _mesh(min_piece=value)


def test_the_command_refuses_a_bad_min_piece_before_loading_anything(tmp_path, capsys):
    assert main(["mesh", str(tmp_path), "--out", str(tmp_path / "x.stl"), "--min-piece", "2"]) == 2
    err = capsys.readouterr().err
    assert "--min-piece must be a fraction of the largest piece's area in (0, 1], got 2.0" in err
