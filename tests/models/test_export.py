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
                        (["--teacher-rays", "-1"], "--teacher-rays must be 0 or more, got -1"),
                        (["--fit-seed", "-3"], "--fit-seed must be 0 or more, got -3"),
                        (["--fit-subpixel", "1.5"], "--fit-subpixel: fit subpixel must be in [0, 1] pixels, got 1.5"),
                        (["--mine-share", "1"], "--mine-share: fit mine_share must be in [0, 1), got 1")):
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
    cfg = RaymarcherConfig(hidden=8, steps=3, grid=16, blend_head=True, mix_head=False)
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


# -- the export's work side by side ------------------------------------------------------------

@pytest.fixture(scope="module")
def small_fast_run(tmp_path_factory) -> Path:
    """A real fast-field run, trained in this process for a few steps on a small synth scene."""
    from radiance_scenes import write_transforms

    from radiance.training import TrainConfig, train

    tmp_path = tmp_path_factory.mktemp("small_fast")
    data = write_transforms(tmp_path / "scene", n=8, size=(24, 18), holdout_every=4)
    options = {"levels": 4, "log2_table_size": 12, "max_resolution": 64, "occupancy_resolution": 16,
               "steps_per_diagonal": 64}
    train(TrainConfig(data=str(data), model="fast", model_options=options, steps=3, threads=2),
          tmp_path / "run", progress="none")
    return tmp_path / "run"


def test_the_teacher_in_parts_is_the_teacher_in_one_run_bit_for_bit(small_fast_run):
    """Runs of whole chunks in threads of their own, joined: every field of the Teacher equal to
    teacher_targets over all rays, for a pool that is not a whole number of chunks, in 2 and 3
    parts, on the fast field's own renderer and on a field without one (uniform samples)."""
    from preview_fixtures import SphereField

    from radiance.data.rays import RayBatcher
    from radiance.distill import Teacher, as_point_field, teacher_targets
    from radiance.evaluation import load_run
    from radiance.export import teacher_in_parts

    model, dataset, _ = load_run(small_fast_run)
    field = as_point_field(model.eval())
    bg = torch.tensor(dataset.background, dtype=torch.float32)
    rays = RayBatcher(dataset).distinct(5000, torch.Generator().manual_seed(0))
    o, d = rays.origins, rays.directions
    chunk = 512
    assert o.shape[0] % chunk and o.shape[0] > 3 * chunk
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        for f, scene in ((field, dataset.scene), (SphereField(), SCENE)):
            with torch.no_grad():
                one = teacher_targets(f, scene, o, d, 16, bg, chunk)
                for parts in (2, 3):
                    split = teacher_in_parts(f, scene, o, d, 16, bg, parts=parts, chunk=chunk)
                    for k in Teacher.FIELDS:
                        assert torch.equal(getattr(split, k), getattr(one, k)), (parts, k)
                assert float(one.opacity.max()) > 0.1  # the rays see something
    finally:
        torch.set_num_threads(threads)
    with pytest.raises(Exception, match="teacher parts must be at least 1"):
        teacher_in_parts(field, dataset.scene, o, d, 16, bg, parts=0)


def test_work_beside_the_fit_returns_its_value_and_raises_its_error():
    from radiance.export import _Beside

    ok = _Beside(lambda a, b: (a + b, torch.get_num_threads()), 2, 3)
    ok.start()
    assert ok.result() == (5, torch.get_num_threads())  # the caller's thread count
    bad = _Beside(lambda: 1 / 0)
    bad.start()
    with pytest.raises(ZeroDivisionError):
        bad.result()


def test_an_export_side_by_side_writes_what_the_one_after_the_other_export_writes(small_fast_run, tmp_path):
    """export_run at 2 threads with the teacher in two runs and the baseline beside the fit, and
    with both one after the other (the march on the caller's 2 threads in both): the same fitted
    Raymarcher (every tensor equal), the same baseline and the same AVR graph's outputs (it holds
    the march and the field)."""
    import shutil

    from radiance.distill import FitConfig
    from radiance.export import export_run
    from radiance.renderers.raymarcher import RaymarcherConfig

    run, other = tmp_path / "run", tmp_path / "run_sequential"
    shutil.copytree(small_fast_run, run)
    shutil.copytree(small_fast_run, other)
    fit = FitConfig(iterations=60, colour_iterations=5, batch=64, colour_batch=256, log_every=20)
    marcher = RaymarcherConfig(hidden=8, steps=2, grid=16)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    timings: dict[str, float] = {}
    try:
        export_run(run, refit=True, fit=fit, marcher_config=marcher, renderers=("avr",), timings_out=timings,
                   march_threads=None)
        export_run(other, refit=True, fit=fit, marcher_config=marcher, renderers=("avr",), side_by_side=False,
                   march_threads=None)
    finally:
        torch.set_num_threads(threads)
    assert {"teacher_s", "volume_s", "march_s", "polish_s", "baseline_s"} <= set(timings)
    a = torch.load(run / "previews" / "raymarcher.pt", weights_only=True)["state_dict"]
    b = torch.load(other / "previews" / "raymarcher.pt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys()
    for k in a:  # tensors, and the colour copy's extra state (its sampler's generator)
        x, y = (a[k], b[k]) if torch.is_tensor(a[k]) else (a[k]["generator"], b[k]["generator"])
        assert torch.equal(x, y), k
    meta = [json.loads({p.key: p.value for p in onnx.load(str(r / "onnx" / "avr.onnx")).metadata_props}["arcscan"])
            for r in (run, other)]
    assert meta[0]["baseline"] == meta[1]["baseline"]
    from radiance.evaluation import load_run

    o, d = example_rays(load_run(run)[1].scene, n=200, seed=1)
    outs = [ort.InferenceSession(str(r / "onnx" / "avr.onnx"), providers=["CPUExecutionProvider"]).run(
        None, {"origins": o.numpy(), "directions": d.numpy()}) for r in (run, other)]
    for x, y in zip(*outs):
        np.testing.assert_array_equal(x, y)


def test_the_march_fits_on_one_thread_and_the_export_gives_the_threads_back(small_fast_run, tmp_path, monkeypatch):
    """With march_threads=1 (the default) torch computes on one thread from the march's first
    progress report to its last, on the caller's two before and after (the polish); the baseline
    beside it chooses what the sequential export chooses; a fit that fails still gives the
    threads back."""
    import shutil

    import radiance.distill as distill
    from radiance.distill import FitConfig
    from radiance.errors import RadianceError
    from radiance.export import export_run
    from radiance.renderers.raymarcher import RaymarcherConfig

    run, other = tmp_path / "run", tmp_path / "run_sequential"
    shutil.copytree(small_fast_run, run)
    shutil.copytree(small_fast_run, other)
    fit = FitConfig(iterations=60, colour_iterations=5, batch=64, colour_batch=256, log_every=20)
    marcher = RaymarcherConfig(hidden=8, steps=2, grid=16)
    seen: list[tuple[str, int]] = []
    polish = distill.polish_colour

    def polish_seeing_threads(*args, **kwargs):
        seen.append(("polish", torch.get_num_threads()))
        return polish(*args, **kwargs)

    monkeypatch.setattr(distill, "polish_colour", polish_seeing_threads)
    monkeypatch.setattr(distill.log, "info", lambda msg, *a: seen.append((msg.split()[0], torch.get_num_threads()))
                        if msg.startswith("fit ") else None)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        export_run(run, refit=True, fit=fit, marcher_config=marcher, renderers=("volume",))
        assert torch.get_num_threads() == 2
        export_run(other, refit=True, fit=fit, marcher_config=marcher, renderers=("volume",), side_by_side=False,
                   march_threads=None)
        monkeypatch.setattr(distill, "polish_colour", lambda *a, **k: (_ for _ in ()).throw(RadianceError("x")))
        with pytest.raises(RadianceError):
            export_run(run, refit=True, fit=fit, marcher_config=marcher, renderers=("volume",))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    # The log line of step 20 comes before its report, that of step 60 before the last one.
    assert seen[:4] == [("fit", 2), ("fit", 1), ("fit", 1), ("polish", 2)], seen
    meta = [json.loads({p.key: p.value for p in onnx.load(str(r / "onnx" / "volume.onnx")).metadata_props}["arcscan"])
            for r in (run, other)]
    assert meta[0]["baseline"]["samples"] == meta[1]["baseline"]["samples"]


def test_jittered_rays_move_within_their_pixel_and_read_the_image_there(small_fast_run):
    """No jitter: the pixel centres' rays and colours bit for bit; full jitter: every ray within
    half a pixel of its centre (by its camera-frame direction), and its colour the bilinear mix
    of the pixels around it (a flat image reads flat; between two pixels, their mean)."""
    from radiance.data.rays import RayBatcher
    from radiance.evaluation import load_run
    from radiance.export import jittered_rays

    _, dataset, _ = load_run(small_fast_run)
    batcher = RayBatcher(dataset)
    flat = torch.randperm(batcher.n * batcher.h * batcher.w, generator=torch.Generator().manual_seed(0))[:3000]
    centre = batcher.rays_at(flat)
    still = jittered_rays(batcher, flat, 0.0, torch.Generator().manual_seed(1))
    assert torch.equal(still.rgb, centre.rgb) and torch.allclose(still.directions, centre.directions, atol=1e-6)
    moved = jittered_rays(batcher, flat, 1.0, torch.Generator().manual_seed(1))
    img = flat // (batcher.h * batcher.w)
    # each ray's pixel coordinates, back through its camera: within +/- 0.5 of the centre's, not on it
    rot = batcher.c2w[img][:, :3, :3]
    fx, fy, cx, cy = batcher.intrinsics[img].unbind(-1)

    def pixel(dirs):
        cam = torch.einsum("bji,bj->bi", rot, dirs)
        return cam[:, 0] / -cam[:, 2] * fx + cx - 0.5, -cam[:, 1] / -cam[:, 2] * fy + cy - 0.5

    (x0, y0), (x1, y1) = pixel(centre.directions), pixel(moved.directions)
    off = torch.stack([x1 - x0, y1 - y0], -1)
    assert float(off.abs().max()) <= 0.5 + 1e-3 and float(off.abs().mean()) > 0.2
    assert torch.equal(moved.origins, centre.origins)
    # the colour lies between the darkest and brightest of the 3 x 3 pixels around the centre
    imgs = batcher.images.to(torch.float32) / 255.0
    pix = flat % (batcher.h * batcher.w)
    py, px = pix // batcher.w, pix % batcher.w
    around = torch.stack([imgs[img, (py + a).clamp(0, batcher.h - 1), (px + b).clamp(0, batcher.w - 1)]
                          for a in (-1, 0, 1) for b in (-1, 0, 1)])
    assert bool((moved.rgb >= around.amin(0) - 1e-6).all() and (moved.rgb <= around.amax(0) + 1e-6).all())
    assert float((moved.rgb - centre.rgb).abs().max()) > 0.0
    # colour "pixel": the same moved rays, each with its own pixel's colour
    own = jittered_rays(batcher, flat, 1.0, torch.Generator().manual_seed(1), colour="pixel")
    assert torch.equal(own.directions, moved.directions) and torch.equal(own.rgb, centre.rgb)
