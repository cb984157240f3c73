"""`radiance mesh`: analytic fields with known surfaces (sphere, hemisphere on the table plane,
hidden pockets), the written files' units and colours, and a real tiny trained fast-field run
through the CLI, bad input included."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from torch import Tensor, nn

from radiance.cli import main
from radiance.errors import RadianceError
from radiance.mesh import MeshOptions, mesh_from_field, parse_box, write_mesh
from radiance import model as radiance_model
from radiance.model import ModelEntry, RadianceModel, register_model
from radiance.scene import SceneBox

SCENE = SceneBox(aabb_min=(-1.0, -1.0, -1.0), aabb_max=(1.0, 1.0, 1.0), near=1.0, far=5.0)
RED = (0.8, 0.1, 0.2)


class BallField(nn.Module):
    """Density `inside` within radius 0.5 (a logistic edge `edge` wide), `core` within
    `core_radius`, `outside` elsewhere; an optional vertical channel of radius 0.05 from the core up through the top. Colour
    RED everywhere, from any direction."""

    def __init__(self, inside: float = 200.0, outside: float = 0.0, core: float | None = None,
                 core_radius: float = 0.35, channel: bool = False, edge: float = 1 / 60) -> None:
        super().__init__()
        self.inside, self.outside, self.core, self.core_radius, self.channel = inside, outside, core, core_radius, channel
        self.edge = edge

    def density(self, points: Tensor) -> Tensor:
        r = torch.linalg.norm(points, dim=-1)
        sigma = self.outside + (self.inside - self.outside) * torch.sigmoid((0.5 - r) / self.edge)
        if self.core is not None:
            hollow = r < self.core_radius
            if self.channel:
                hollow |= (torch.linalg.norm(points[:, :2], dim=-1) < 0.05) & (points[:, 2] > 0)
            sigma = torch.where(hollow & (r < 0.5), torch.full_like(sigma, self.core), sigma)
        return sigma

    def query(self, points: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        return self.density(points), torch.tensor(RED).expand(points.shape[0], 3)


def _mesh(field: nn.Module, **kw):
    """The ball's mesh at 48 points across; its surface by the density threshold alone (the
    midpoint of its edge) unless `hidden` is given."""
    recorded = kw.pop("recorded", None)
    opts = replace(MeshOptions(resolution=48, threshold=100.0, hidden=1e6), **kw)
    return mesh_from_field(field, SCENE, opts, recorded, name="ball")


def test_a_ball_comes_out_watertight_at_its_radius_with_the_fields_colour():
    m = _mesh(BallField())
    r = np.linalg.norm(m.vertices, axis=1)
    voxel = m.info["voxel"]
    assert abs(r.mean() - 0.5) < 0.1 * voxel and r.max() - r.min() < voxel
    tm = m.trimesh()
    assert m.info["watertight"] and tm.is_watertight and tm.is_winding_consistent
    # Positive: the faces point outward; a little under the ball's, as any inscribed polyhedron.
    assert tm.volume == pytest.approx(4 / 3 * math.pi * 0.5**3, rel=0.03)
    assert np.all(np.abs(m.colours.astype(int) - np.round(np.array(RED) * 255)) <= 1)


def test_no_field_evaluation_takes_more_than_chunk_points_and_the_grid_is_the_same():
    # A slab of a fine grid (here 50 x 50 points a layer) holds more points than one evaluation
    # may take: the field's temporaries, not the grid, would set the peak memory.
    from radiance.mesh import Grid, log_density_grid

    field, sizes = BallField(), []

    def density(points: Tensor) -> Tensor:
        sizes.append(len(points))
        return field.density(points)

    grid = Grid.around(np.array([-0.6, -0.6, -0.6]), np.array([0.6, 0.6, 0.6]), 48)
    small, top, low = log_density_grid(density, grid, chunk=1000)
    assert max(sizes) <= 1000 and len(sizes) > grid.shape[2]
    sizes.clear()
    whole, top_w, low_w = log_density_grid(density, grid, chunk=1 << 20)
    assert max(sizes) > 1000
    # Equal but for the last bit of float32 vector maths, which may round differently per batch.
    np.testing.assert_allclose(small, whole, rtol=1e-6)
    assert top == pytest.approx(top_w, rel=1e-6) and low == pytest.approx(low_w, rel=1e-6)


def test_the_recorded_object_box_cuts_at_the_table_plane_exactly():
    # As a scan records it: the object's box, its bottom on the turntable's top plane (z = 0).
    m = _mesh(BallField(), recorded=(np.array([-0.5, -0.5, 0.0]), np.array([0.5, 0.5, 0.5])), margin=0.1)
    voxel = m.info["voxel"]
    z, r = m.vertices[:, 2], np.linalg.norm(m.vertices[:, :2], axis=1)
    assert z.min() > -1e-9
    # The bottom is flat on the plane; only at the rim does the ball's own edge shape it.
    cap = np.abs(z) < 1e-9
    assert np.all(cap[(z < 0.5 * voxel) & (r < 0.5 - voxel)])
    assert r[cap].max() == pytest.approx(0.5, abs=voxel)
    assert m.info["watertight"] and "turntable" in m.info["box_source"]
    assert m.trimesh().volume == pytest.approx(2 / 3 * math.pi * 0.5**3, rel=0.03)


class BallOnTable(nn.Module):
    """A ball of radius 0.3 resting on a soft turntable: density 200 below z = 0, its edge 0.02
    wide, so a skirt of it rises above the plane."""

    def density(self, points: Tensor) -> Tensor:
        ball = 200.0 * torch.sigmoid(
            (0.3 - torch.linalg.norm(points - torch.tensor([0.0, 0.0, 0.3]), dim=-1)) * 60.0)
        table = 200.0 * torch.sigmoid(-points[:, 2] / 0.02)
        return torch.maximum(ball, table)

    def query(self, points: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        return self.density(points), torch.tensor(RED).expand(points.shape[0], 3)


def test_the_turntables_blur_above_its_plane_does_not_join_the_object():
    recorded = (np.array([-0.3, -0.3, 0.0]), np.array([0.3, 0.3, 0.6]))
    m = _mesh(BallOnTable(), recorded=recorded, margin=0.05, resolution=64, hidden=MeshOptions.hidden)
    assert m.info["base_layers_settled"] >= 1 and m.info["watertight"]
    # With a skirt the part's foot would reach the margin (0.35); without, it is no wider than the
    # ball. (Rays along x and y cross more of the blur toward the box's diagonals, where a little
    # of the skirt is left.)
    foot = m.vertices[:, 2] < 0.1
    assert np.abs(m.vertices[foot, :2]).max() < 0.3 + m.info["voxel"]
    assert np.abs(m.vertices[:, :2]).max() < 0.35 - m.info["voxel"]
    assert m.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)


def test_an_explicit_box_wins_and_is_clipped_to_the_scene():
    m = _mesh(BallField(), box=((-2.0, -2.0, -0.25), (2.0, 2.0, 2.0)))
    assert m.info["box"][0] == [-1.0, -1.0, -0.25] and m.info["box_source"] == "--box"
    assert m.vertices[:, 2].min() == pytest.approx(-0.25, abs=1e-9)


def test_low_density_pockets_inside_an_opaque_object_are_filled():
    full = 4 / 3 * math.pi * 0.5**3
    # An enclosed pocket: no light reaches it, and the outside cannot reach it through the grid.
    # (Thresholds at the edge's midpoint, so the outer surface is the ball's.)
    pocket = _mesh(BallField(inside=2000.0, core=1.0), threshold=1000.0).trimesh()
    assert pocket.volume == pytest.approx(full, rel=0.03) and pocket.is_watertight
    # A pocket open to the outside through a thin channel: only the hidden-depth rule fills the
    # parts of it that no axis direction sees.
    leaky = BallField(inside=2000.0, core=1.0, channel=True)
    filled = _mesh(leaky, threshold=1000.0, hidden=MeshOptions.hidden).trimesh()
    hollow = _mesh(leaky, threshold=1000.0).trimesh()
    core = 4 / 3 * math.pi * 0.35**3
    assert filled.volume > full - 0.2 * core
    assert hollow.volume < full - 0.8 * core
    assert filled.is_watertight and hollow.is_watertight


def test_cavities_are_found_within_the_insides_box_as_over_the_whole_grid():
    from scipy import ndimage

    from radiance.mesh import fill_cavities

    rng = np.random.default_rng(3)
    for trial in range(6):
        # Random solid blobs off-centre in a grid whose outer layer is outside (as close_box
        # leaves it): closed shells with pockets, open cups, pockets touching the blobs' box.
        levels = -np.ones((40, 30, 24), np.float32)
        x, y, z = np.meshgrid(*(np.arange(n) for n in levels.shape), indexing="ij")
        for _ in range(3):
            c, r = rng.uniform([8, 6, 5], [26, 22, 18]), rng.uniform(3, 8)
            shell = np.abs(np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - r) < 1.2
            if trial % 2:
                shell &= z < c[2] + r * 0.7  # an opening at the top: no pocket
            levels[shell] = 1.0
        levels[[0, -1]] = levels[:, [0, -1]] = levels[:, :, [0, -1]] = -1.0
        outside = levels <= 0
        labels, _ = ndimage.label(outside)
        expected = levels.copy()
        expected[outside & (labels != labels[0, 0, 0])] = 0.5
        got = levels.copy()
        count = fill_cavities(got)
        np.testing.assert_array_equal(got, expected)
        assert count == int((expected != levels).sum())
    assert fill_cavities(-np.ones((5, 5, 5), np.float32)) == 0


def test_fog_below_the_threshold_is_not_the_object():
    m = _mesh(BallField(outside=20.0))
    assert abs(np.linalg.norm(m.vertices, axis=1).mean() - 0.5) < 0.2 * m.info["voxel"]


def test_a_soft_edge_is_the_surface_where_its_light_is_absorbed():
    # From outside to radius r, the optical depth of the edge is inside * edge * softplus((0.5 - r)
    # / edge) along the radius: e^-0.5 of the light is left at r = 0.5 - edge ln(e^0.5 - 1), 0.52.
    # An axis ray is radial only at the five poles it comes from; elsewhere it crosses the edge
    # aslant, through more of it, so the surface lies a little farther out. (No light comes from
    # below, the turntable's side, so the lower half is left out.)
    ball = BallField(inside=20.0, edge=0.05)
    assert abs(np.linalg.norm(_mesh(ball, threshold=10.0).vertices, axis=1).mean() - 0.5) < 0.003
    m = _mesh(ball, threshold=10.0, hidden=0.5, resolution=64)
    voxel = m.info["voxel"]
    r = np.linalg.norm(m.vertices, axis=1)
    n = m.vertices / r[:, None]
    expect = 0.5 - 0.05 * math.log(math.expm1(0.5))
    pole = (np.abs(n).max(1) > 0.995) & (n[:, 2] > -0.5)
    assert np.all(np.abs(r[pole] - expect) < 0.05 * voxel)
    upper = n[:, 2] > 0
    assert expect - 0.05 * voxel < r[upper].min() and r[upper].max() < 0.55


def test_stl_is_in_millimetres_ply_and_glb_carry_the_colours(tmp_path):
    m = _mesh(BallField())
    extent = m.vertices.max(0) - m.vertices.min(0)
    assert write_mesh(m, tmp_path / "part.stl") == "mm"
    stl = trimesh.load(tmp_path / "part.stl")
    np.testing.assert_allclose(stl.extents, 1000 * extent, rtol=1e-5)
    assert stl.is_watertight
    assert write_mesh(m, tmp_path / "part.ply") == "mm"
    ply = trimesh.load(tmp_path / "part.ply")
    np.testing.assert_allclose(ply.extents, 1000 * extent, rtol=1e-5)
    assert np.array_equal(ply.visual.vertex_colors[:, :3], m.colours)
    assert write_mesh(m, tmp_path / "part.glb") == "m"
    glb = trimesh.load(tmp_path / "part.glb", force="mesh")
    np.testing.assert_allclose(glb.extents, extent, rtol=1e-5)
    assert np.all(np.abs(glb.visual.vertex_colors[:, :3].astype(int) - m.colours.astype(int)) <= 1)
    with pytest.raises(RadianceError, match=r"part\.obj.*\.stl"):
        write_mesh(m, tmp_path / "part.obj")


def test_smoothing_and_decimation_keep_the_ball():
    m = _mesh(BallField(), smooth=5, faces=2000)
    assert len(m.faces) <= 2000 and m.info["watertight"]
    assert np.linalg.norm(m.vertices, axis=1).mean() == pytest.approx(0.5, abs=0.01)


def test_thresholds_that_give_nothing_are_errors_naming_the_field_and_the_value():
    with pytest.raises(RadianceError, match=r"^ball at threshold 1e\+06: no surface.*highest density 200"):
        _mesh(BallField(), threshold=1e6, hidden=1e9)
    with pytest.raises(RadianceError, match=r"^ball at threshold 1: no surface, the density is above"):
        _mesh(BallField(outside=20.0), threshold=1.0)
    with pytest.raises(RadianceError, match="--threshold must be a positive"):
        _mesh(BallField(), threshold=-3.0)
    for text in ("1,2,3", "0,0,0,1,1,x", "0,0,0,1,-1,1"):
        with pytest.raises(RadianceError, match="--box"):
            parse_box(text)


# -- a real run through the CLI -------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """The real fast field, trained for a few seconds on a sphere scene whose transforms.json
    records an object box as an ArcScan scan does (the sphere's upper half, on the plane z = 0)."""
    from radiance_scenes import write_transforms

    root = tmp_path_factory.mktemp("mesh")
    data = write_transforms(root / "scene", n=8, size=(24, 18), holdout_every=4)
    meta = json.loads(data.read_text())
    meta["arcscan"] = {"scene_aabb": [[-1.0, -1.0, 0.0], [1.0, 1.0, 1.0]]}
    data.write_text(json.dumps(meta))
    run = root / "run"
    small = ["--set", "levels=4", "--set", "log2_table_size=12", "--set", "max_resolution=64",
             "--set", "occupancy_resolution=16", "--set", "steps_per_diagonal=64"]
    assert main(["train", "--data", str(data), "--out", str(run), "--steps", "60", "--threads", "1",
                 "--progress", "none", *small]) == 0
    return run


def test_mesh_command_writes_a_watertight_part_cut_at_the_recorded_table_plane(tiny_run, tmp_path, capsys):
    out = tmp_path / "part.ply"
    assert main(["mesh", str(tiny_run), "--out", str(out), "--resolution", "32", "--threads", "1"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.endswith(f"-> {out}") and " watertight, " in line and " mm " in line
    ply = trimesh.load(out)
    assert ply.is_watertight and len(ply.faces) > 100
    assert ply.bounds[0][2] == pytest.approx(0.0, abs=1e-6)  # mm, on the recorded table plane
    assert ply.visual.vertex_colors.shape == (len(ply.vertices), 4)


def test_mesh_command_json_is_one_line_a_service_reads(tiny_run, tmp_path, capsys):
    out = tmp_path / "mesh" / "part.stl"
    assert main(["mesh", str(tiny_run), "--out", str(out), "--resolution", "16", "--threads", "1", "--json"]) == 0
    (line,) = capsys.readouterr().out.strip().splitlines()
    info = json.loads(line)
    stl = trimesh.load(out)
    assert info["mesh"] == str(out) and (info["format"], info["unit"], info["resolution"]) == ("stl", "mm", 16)
    assert info["faces"] == len(stl.faces) > 0 and info["watertight"] is stl.is_watertight
    assert info["size"] == pytest.approx(list(stl.extents), abs=1e-3)


def test_mesh_command_errors_are_one_line_naming_the_run_and_the_value(tiny_run, tmp_path, capsys):
    out = tmp_path / "part.stl"
    assert main(["mesh", str(tiny_run), "--out", str(out), "--resolution", "16", "--threshold", "1e12",
                 "--hidden", "1e12"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"radiance mesh: error: {tiny_run} at threshold 1e+12: no surface")
    assert "\n" not in err and not out.exists()
    assert main(["mesh", str(tmp_path), "--out", str(out)]) == 2
    assert "not a run directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["mesh", str(tiny_run), "--out", str(out), "--box", "1,2,3"])
    assert "--box must be six numbers" in capsys.readouterr().err


@dataclass
class NoDensityConfig:
    pass


class NoDensityModel(RadianceModel):
    """A model that renders but offers no density at points (as a plugin might)."""

    def __init__(self, config: NoDensityConfig, scene: SceneBox) -> None:
        super().__init__()

    def render_rays(self, origins, directions, near, far, background, training):  # pragma: no cover
        raise NotImplementedError


def test_a_run_whose_model_has_no_density_field_is_refused_by_name(tiny_run, tmp_path, capsys, monkeypatch):
    # Registered for this test only: the registry is the process's, and other tests (the model
    # catalogue's) hold it to the built-in models.
    monkeypatch.setattr(radiance_model, "_REGISTRY", dict(radiance_model._REGISTRY))
    register_model(ModelEntry("no-density", __name__, "NoDensityConfig", "NoDensityModel"))
    run = tmp_path / "run"
    run.mkdir()
    cfg = json.loads((tiny_run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "model": "no-density", "model_options": {}}))
    torch.save({"model": {}, "step": 0, "config": {"model": "no-density"}}, run / "checkpoint.pt")
    assert main(["mesh", str(run), "--out", str(tmp_path / "x.stl")]) == 2
    err = capsys.readouterr().err
    assert f"{run}: its model (NoDensityModel) has no density field to mesh" in err


def test_bench_scores_a_mesh_of_a_tiny_synth_scan_against_the_gear(tmp_path, capsys):
    """bench/mesh.py end to end on a real `arcscan synth` scan (the gear it records) and a few
    training steps: every column of the table, the picture, and a clear error for a run that is
    not of the simulated gear."""
    import importlib.util
    import subprocess
    import sys

    scan = tmp_path / "scan"
    subprocess.run([str(Path(sys.executable).with_name("arcscan")), "synth", "--views", "6", "--holdout", "1",
                    "--size", "32x24", "--out", str(scan)], check=True, capture_output=True, timeout=300)
    run = tmp_path / "run"
    assert main(["train", "--data", str(scan), "--out", str(run), "--steps", "5", "--threads", "1", "--progress",
                 "none", "--set", "levels=4", "--set", "log2_table_size=12", "--set", "occupancy_resolution=16"]) == 0
    path = Path(__file__).resolve().parents[2] / "bench" / "mesh.py"
    spec = importlib.util.spec_from_file_location("bench_mesh", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    capsys.readouterr()
    # Five steps leave no surface at the default threshold; a low one meshes the fog the run has.
    assert bench.main([str(run), "--resolution", "16", "--samples", "2000", "--threads", "1",
                       "--thresholds", "1e-3", "--image-width", "64"]) == 0
    out = capsys.readouterr().out
    assert "| Chamfer mean mm |" in out and "F@1mm" in out and "watertight" in out
    assert "time per phase" in out
    assert "| read run | grid | carving | levels | marching_cubes | cleanup | flat_tops | colours | total |" in out
    result = json.loads((run / "bench" / "mesh.json").read_text())
    row = result["rows"][0]
    assert {"chamfer_mean_mm", "chamfer_p95_mm", "normal_consistency", "fscore_0.5mm", "fscore_1mm",
            "volume_error_pct", "bbox_error_pct", "watertight"} <= set(row)
    assert row["cpu_s"]["total"] > 0 and len(row["load_average"]) == 2 and row["pieces"][0] >= 1
    assert (run / "bench" / "mesh.png").stat().st_size > 0
    # A sweep over carving, its report elsewhere: the run's own bench folder is left as it was.
    before = (run / "bench" / "mesh.json").read_bytes()
    report = tmp_path / "report"
    assert bench.main([str(run), "--resolution", "16", "--samples", "2000", "--threads", "1",
                       "--thresholds", "1e-3", "--carve", "0,0.15", "--image-width", "64",
                       "--report-dir", str(report)]) == 0
    rows = json.loads((report / "mesh.json").read_text())["rows"]
    assert [r["carve"] for r in rows] == [None, 0.15] and (report / "mesh.png").is_file()
    assert "| off |" in capsys.readouterr().out and (run / "bench" / "mesh.json").read_bytes() == before
    meta = json.loads((scan / "transforms.json").read_text())
    del meta["arcscan"]["source"]
    (scan / "transforms.json").write_text(json.dumps(meta))
    assert bench.main([str(run), "--resolution", "16"]) == 2
    assert "no arcscan.source.gear" in capsys.readouterr().err


def test_bench_ground_truth_of_another_object_is_all_its_parts(tmp_path):
    import importlib.util

    from hostd.simworld.objects import make_object

    path = Path(__file__).resolve().parents[2] / "bench" / "mesh.py"
    spec = importlib.util.spec_from_file_location("bench_mesh", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    (tmp_path / "transforms.json").write_text(json.dumps({"arcscan": {"source": {"object": "cup", "seed": 0}}}))
    v, f = bench.ground_truth(tmp_path)
    parts = make_object("cup", 0).parts
    assert len(parts) > 1 and len(v) == sum(len(p.vertices) for p in parts)
    assert len(f) == sum(len(p.faces) for p in parts) and f.max() == len(v) - 1
    # Each part closed and outward, so the whole has the parts' volumes.
    whole = trimesh.Trimesh(v, f, process=False).volume
    assert whole == pytest.approx(sum(trimesh.Trimesh(p.vertices, p.faces, process=False).volume for p in parts))
    assert whole > 0
