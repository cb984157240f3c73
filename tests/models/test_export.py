"""ONNX export of the three preview graphs: parity with torch on random rays through onnxruntime,
dynamic ray count, metadata, and a whole run directory (the real fast field) exported end to end.

Tolerance: float32 graphs, max |onnx - torch| <= 1e-4 on rgb and on depth relative to far, far
under 1e-3 relative.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from preview_fixtures import SCENE, exported, sphere_field  # noqa: F401
from radiance.export import OUTPUTS, RENDERERS, example_rays

TOL = 1e-4


def _random_rays(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random rays aimed near the box (and some well off it), unlike the export's example rays."""
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g)
    o = 3.5 * o / torch.linalg.norm(o, dim=-1, keepdim=True)
    target = 1.6 * (torch.rand(n, 3, generator=g) - 0.5)
    d = target - o + 0.3 * torch.randn(n, 3, generator=g)
    return o, d / torch.linalg.norm(d, dim=-1, keepdim=True)


@torch.no_grad()
def _opacity(graph: torch.nn.Module, o: torch.Tensor, d: torch.Tensor) -> np.ndarray:
    from radiance.export import AVRGraph, VolumeGraph
    from radiance.renderers.avr import render_avr

    if isinstance(graph, VolumeGraph):
        return graph(o, d)[2].numpy()
    if isinstance(graph, AVRGraph):
        return render_avr(graph.field, graph.marcher, o, d, graph.background, graph.config,
                          skip_empty=True)["opacity"].numpy()
    return np.ones(o.shape[0])  # the Raymarcher's depth is its final march distance, always defined


@pytest.mark.parametrize("renderer", RENDERERS)
def test_onnx_graph_matches_torch_on_random_rays(exported, renderer):
    _, paths, graphs, _ = exported
    sess = ort.InferenceSession(str(paths[renderer]), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["origins", "directions"]
    assert [o.name for o in sess.get_outputs()] == list(OUTPUTS[renderer])
    for n, seed in ((1, 1), (777, 2)):  # neither is the 64 rays it was exported with
        o, d = _random_rays(n, seed)
        got = sess.run(None, {"origins": o.numpy(), "directions": d.numpy()})
        with torch.no_grad():
            want = [t.numpy() for t in graphs[renderer](o, d)]
        assert got[0].shape == (n, 3) and got[1].shape == (n,)
        np.testing.assert_allclose(got[0], want[0], rtol=0, atol=TOL)
        # Expected depth divides by opacity, so on rays that barely touch the sphere it is
        # ill-conditioned in any precision; compare it where the ray is at least 1% opaque.
        sure = _opacity(graphs[renderer], o, d) > 0.01
        assert sure.sum() > n // 5 or n == 1
        np.testing.assert_allclose(got[1][sure] / SCENE.far, want[1][sure] / SCENE.far, rtol=0, atol=TOL)
        if renderer == "volume":
            np.testing.assert_allclose(got[2], want[2], rtol=0, atol=TOL)
    if n > 1:
        assert got[0].std() > 0.01, "a constant image would pass the shape checks; this one must not be"


@pytest.mark.parametrize("renderer", ("raymarcher", "avr"))
def test_graphs_that_skip_empty_rays_run_when_every_ray_or_none_is_empty(exported, renderer):
    """The skip's index list is data-dependent: a batch where no ray hits anything gives an empty
    one, a batch where every ray does gives all of them."""
    _, paths, graphs, spec = exported
    sess = ort.InferenceSession(str(paths[renderer]), providers=["CPUExecutionProvider"])
    away_o = torch.tensor([[3.0, 3.0, 0.0], [0.0, 0.0, 4.0], [-3.0, 0.5, 0.5]])
    away_d = torch.nn.functional.normalize(away_o, dim=-1)  # pointing away from the box
    rgb, depth = sess.run(None, {"origins": away_o.numpy(), "directions": away_d.numpy()})
    np.testing.assert_allclose(rgb, np.broadcast_to(np.asarray(spec.background, np.float32), (3, 3)), atol=1e-6)
    assert np.all(depth == SCENE.far)
    at_o = torch.tensor([[3.0, 0.0, 0.0], [0.0, -3.0, 0.0], [0.0, 0.0, 3.0]])
    at_d = -torch.nn.functional.normalize(at_o, dim=-1)  # straight at the sphere
    rgb, depth = sess.run(None, {"origins": at_o.numpy(), "directions": at_d.numpy()})
    with torch.no_grad():
        want = graphs[renderer](at_o, at_d)
    np.testing.assert_allclose(rgb, want[0].numpy(), atol=TOL)
    assert np.all(depth < SCENE.far - 0.5)


def test_the_dynamo_exporter_writes_the_same_graph_as_the_trace(exported):
    """The trace is the default (seconds, not minutes); torch.export stays selectable for the day the
    TorchScript exporter goes, and must give the same renders."""
    from radiance.errors import RadianceError
    from radiance.export import capture_graph

    _, paths, graphs, spec = exported
    traced = ort.InferenceSession(str(paths["raymarcher"]), providers=["CPUExecutionProvider"])
    model = capture_graph(graphs["raymarcher"], "raymarcher", spec.scene, exporter="dynamo")
    dynamo = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    o, d = _random_rays(300, 5)
    feed = {"origins": o.numpy(), "directions": d.numpy()}
    for a, b in zip(traced.run(None, feed), dynamo.run(None, feed)):
        np.testing.assert_allclose(a, b, rtol=0, atol=TOL)
    with pytest.raises(RadianceError, match="unknown ONNX exporter 'jit'; choose from trace, dynamo"):
        capture_graph(graphs["raymarcher"], "raymarcher", spec.scene, exporter="jit")


def test_origins_and_directions_stay_separate_inputs(exported):
    """torch.export merges example inputs that are the same tensor; the graph would then read one
    array for both. Feeding rays whose origins differ from their directions proves it did not."""
    _, paths, graphs, _ = exported
    sess = ort.InferenceSession(str(paths["volume"]), providers=["CPUExecutionProvider"])
    o, d = _random_rays(50, 5)
    got = sess.run(None, {"origins": o.numpy(), "directions": d.numpy()})[0]
    swapped = sess.run(None, {"origins": (o * 0 + d * 3).numpy(), "directions": d.numpy()})[0]
    assert np.abs(got - swapped).max() > 0.05
    o2, d2 = example_rays(SCENE)
    assert not torch.equal(o2, d2)


def test_metadata_names_the_scene_and_quality(exported):
    _, paths, _, spec = exported
    for r, path in paths.items():
        model = onnx.load(str(path))
        props = {p.key: p.value for p in model.metadata_props}
        meta = json.loads(props["arcscan"])
        assert meta["renderer"] == r and meta["format"] == 1
        assert meta["scene_box"] == {"aabb_min": list(SCENE.aabb_min), "aabb_max": list(SCENE.aabb_max)}
        assert (meta["near"], meta["far"]) == (SCENE.near, SCENE.far)
        assert meta["training_psnr"] == 31.5 and float(props["training_psnr"]) == 31.5
        assert json.loads(props["scene_box"])["aabb_max"] == [1.0, 1.0, 1.0]
    avr = json.loads({p.key: p.value for p in onnx.load(str(paths["avr"])).metadata_props}["arcscan"])["avr"]
    assert avr == spec.avr.to_dict() and {"samples", "delta", "fill", "window", "reach"} <= set(avr)


def test_graphs_use_no_grid_sample_and_no_loops(exported):
    _, paths, _, _ = exported
    for path in paths.values():
        ops = {n.op_type for n in onnx.load(str(path)).graph.node}
        assert not ops & {"GridSample", "Loop", "Scan", "LSTM", "If"}, ops


def test_export_command_fits_and_exports_a_trained_fast_field_run_that_matches_torch(tmp_path):
    """The real default field, trained for a few steps by the real CLI, then `radiance export`
    (the AVR graph: it holds the march and the fast field's window rendering), then parity."""
    from radiance_scenes import write_transforms

    from radiance.distill import as_point_field, load_raymarcher
    from radiance.evaluation import load_run
    from radiance.export import AVRGraph
    from radiance.renderers.avr import AVRConfig

    data = write_transforms(tmp_path / "scene", n=8, size=(24, 18), holdout_every=4)
    run = tmp_path / "run"
    py = sys.executable
    small = ["--set", "levels=4", "--set", "log2_table_size=12", "--set", "max_resolution=64",
             "--set", "occupancy_resolution=16", "--set", "steps_per_diagonal=64"]
    subprocess.run([py, "-m", "radiance", "train", "--data", str(data), "--out", str(run), "--steps", "3",
                    "--threads", "1", "--progress", "none", *small], check=True, capture_output=True, timeout=300)
    res = subprocess.run([py, "-m", "radiance", "export", str(run), "--fit-iterations", "4", "--colour-iterations", "3", "--hidden", "8",
                          "--steps", "2", "--grid", "16", "--volume-samples", "16", "--only", "avr",
                          "--threads", "1"], capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-2000:]
    path = run / "onnx" / "avr.onnx"
    assert f"avr: {path}" in res.stdout
    meta = json.loads({p.key: p.value for p in onnx.load(str(path)).metadata_props}["arcscan"])
    assert meta["model"] == "fast" and meta["camera"]["width"] == 24
    assert meta["raymarcher_fit"]["field"] == "frozen"
    assert meta["raymarcher_fit"]["colour"] == "fine-tuned copy"

    model, dataset, _ = load_run(run)
    marcher, _ = load_raymarcher(run / "previews" / "raymarcher.pt", as_point_field(model.eval()))
    graph = AVRGraph(as_point_field(model.eval()), marcher.eval(), torch.tensor(dataset.background), AVRConfig())
    lo, hi = torch.tensor(dataset.scene.aabb_min), torch.tensor(dataset.scene.aabb_max)
    g = torch.Generator().manual_seed(0)
    o = torch.from_numpy(dataset.c2w[:, :3, 3]).float()[torch.randint(0, len(dataset), (300,), generator=g)]
    target = lo + (hi - lo) * torch.rand(300, 3, generator=g)
    d = (target - o) / torch.linalg.norm(target - o, dim=-1, keepdim=True)
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
        None, {"origins": o.numpy(), "directions": d.numpy()})
    with torch.no_grad():
        want = graph(o, d)
    np.testing.assert_allclose(got[0], want[0].numpy(), rtol=0, atol=TOL)

    # The bounds script reads the same run: every row scored, and the march's depth error.
    script = Path(__file__).resolve().parents[2] / "bench" / "preview_bounds.py"
    res = subprocess.run([py, str(script), str(run), "--views", "1", "--samples", "16", "--threads", "1"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.splitlines()
    assert any(line.startswith("AVR (fitted)") for line in lines), res.stdout
    assert any(line.startswith("one point at its depth, Raymarcher's colour") for line in lines), res.stdout
    assert "march depth error" in res.stdout
    assert subprocess.run([py, str(script), str(tmp_path)], capture_output=True, text=True,
                          timeout=120).returncode == 2


def test_export_of_a_folder_that_is_not_a_run_is_a_one_line_error(tmp_path, capsys):
    from radiance.cli import main

    assert main(["export", str(tmp_path)]) != 0
    err = capsys.readouterr().err
    assert "not a run directory" in err and "Traceback" not in err


def test_a_bad_avr_or_teacher_option_is_refused_before_any_work(tmp_path, capsys):
    """Named in one line before the run is even read (the fit would take minutes first)."""
    from radiance.cli import main

    for args, words in ((["--avr-samples", "0"], "AVR samples must be at least 1, got 0"),
                        (["--teacher-rays", "-1"], "--teacher-rays must be 0 or more, got -1")):
        assert main(["export", str(tmp_path), *args]) != 0
        err = capsys.readouterr().err
        assert words in err and "not a run directory" not in err and "Traceback" not in err, err


def test_a_raymarcher_whose_rays_blend_three_colours_exports_a_graph_that_matches_torch(sphere_field, tmp_path):
    """The blend head's rays (rays_to_blend) are a second data-dependent subset inside the skip's:
    a march whose head blends some rays and not others, its graph against torch."""
    import math

    from radiance.distill import build_feature_volume
    from radiance.export import PreviewSpec, RaymarcherGraph, export_previews
    from radiance.renderers.raymarcher import Raymarcher, RaymarcherConfig, rays_to_blend

    torch.manual_seed(0)
    cfg = RaymarcherConfig(hidden=8, steps=3, grid=16, blend_head=True)
    marcher = Raymarcher(SCENE, build_feature_volume(sphere_field, SCENE, cfg), cfg).eval()
    with torch.no_grad():  # shares that vary with the ray, about half of them over blend_min
        last = marcher.blend_head[2]
        last.weight.normal_(0.0, 1.5)
        last.bias.zero_()
        last.bias[3:].fill_(math.log(math.expm1(1.5)))
        o, d = _random_rays(600, 5)
        logits = marcher.march(o, d)["blend_logits"]
        # The centre's bias at which a ray's two side shares make blend_min: its median over rays.
        need = torch.logsumexp(logits[:, [0, 2]], dim=-1) + math.log((1.0 - cfg.blend_min) / cfg.blend_min) - logits[:, 1]
        last.bias[1] = need.median()
    spec = PreviewSpec(sphere_field, marcher, SCENE, (1.0, 1.0, 1.0), volume_samples=16,
                       info={"camera": {"centre": [0.0, 0.0, 0.0], "radius": 3.0, "elevation_deg": 25.0,
                                        "fov_x_deg": 55.0, "width": 40, "height": 30, "up": [0.0, 0.0, 1.0]}})
    path = export_previews(spec, tmp_path / "onnx", renderers=("raymarcher",))["raymarcher"]
    graph = RaymarcherGraph(sphere_field, marcher, torch.ones(3)).eval()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        m = marcher.march(o, d)
        _, blended = rays_to_blend(m, m["hit"] & (m["opacity"] >= cfg.skip_below), cfg.blend_min)
        want = graph(o, d)
    n_hit = int(m["hit"].sum())
    assert 0.1 * n_hit < blended.shape[0] < 0.9 * n_hit, (blended.shape[0], n_hit)
    got = sess.run(None, {"origins": o.numpy(), "directions": d.numpy()})
    np.testing.assert_allclose(got[0], want[0].numpy(), rtol=0, atol=TOL)
    np.testing.assert_allclose(got[1] / SCENE.far, want[1].numpy() / SCENE.far, rtol=0, atol=TOL)
