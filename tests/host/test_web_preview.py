"""The preview's pieces inside hostd: rays from the per-size direction cache, the scene-box cull,
a frame composed from a real onnxruntime session (one pass, or a coarse pass then the blocks
near what it found), the session's settings and its cached optimised graph, the one-thread
worker that drops stale views, and the page's listening socket (Nagle off on what it accepts).

The graphs are tiny ONNX files written here with onnx's helpers (rgb = |directions|, or that
only where the ray points along +x and the background elsewhere; depth = the sum of the
origins), carrying the `arcscan` metadata the exported previews have.
"""

from __future__ import annotations

import asyncio
import json
import math
import socket
import threading

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from hostd.config import ConfigError, load
from hostd.errors import HostdError
from hostd.web import WebError, _view_request, listen_socket
from hostd.web.preview import PreviewError, Previews, Renderer, Stages, Worker, open_session

CAMERA = {"centre": [0.1, -0.2, 0.05], "radius": 3.0, "fov_x_deg": 50.0, "elevation_deg": 30.0,
          "up": [0.0, 0.0, 1.0]}
BOX = {"aabb_min": [-0.5, -0.5, -0.5], "aabb_max": [0.5, 0.5, 0.5]}
BACKGROUND = [0.2, 0.4, 0.6]


def write_graph(path, sphere: float | None = None, scale: float = 1.0):
    """A preview graph at `path`: rgb = scale * |directions|; with `sphere`, that only on rays
    that pass within that distance of the world's origin (a ball, the 'object') and the
    background on the rest (a miss)."""
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["n_rays", 3]) for n in ("origins", "directions")]
    outputs = [helper.make_tensor_value_info("rgb", TensorProto.FLOAT, ["n_rays", 3]),
               helper.make_tensor_value_info("depth", TensorProto.FLOAT, ["n_rays"])]
    const = [helper.make_tensor("scale", TensorProto.FLOAT, [1], [scale])]
    nodes = [helper.make_node("Abs", ["directions"], ["abs"]),
             helper.make_node("Mul", ["abs", "scale"], ["colour" if sphere is not None else "rgb"]),
             helper.make_node("ReduceSum", ["origins"], ["depth"], keepdims=0, axes=[1])]
    if sphere is not None:  # closest point to the origin p = o - (o.d) d; hit where |p|^2 < r^2
        const += [helper.make_tensor("r2", TensorProto.FLOAT, [1], [sphere * sphere]),
                  helper.make_tensor("background", TensorProto.FLOAT, [1, 3], BACKGROUND)]
        nodes += [helper.make_node("Mul", ["origins", "directions"], ["od3"]),
                  helper.make_node("ReduceSum", ["od3"], ["od"], keepdims=1, axes=[1]),
                  helper.make_node("Mul", ["od", "directions"], ["along"]),
                  helper.make_node("Sub", ["origins", "along"], ["p"]),
                  helper.make_node("Mul", ["p", "p"], ["p2"]),
                  helper.make_node("ReduceSum", ["p2"], ["dist2"], keepdims=1, axes=[1]),
                  helper.make_node("Less", ["dist2", "r2"], ["hit"]),
                  helper.make_node("Where", ["hit", "colour", "background"], ["rgb"])]
    model = helper.make_model(helper.make_graph(nodes, "preview", inputs, outputs, initializer=const),
                              opset_imports=[helper.make_opsetid("", 11)])
    model.ir_version = 7
    meta = {"format": 1, "camera": CAMERA, "scene_box": BOX, "near": 0.5, "far": 6.0, "background": BACKGROUND}
    helper.set_model_props(model, {"arcscan": json.dumps(meta)})
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def renderer(tmp_path_factory) -> Renderer:
    return Renderer(write_graph(tmp_path_factory.mktemp("onnx") / "raymarcher.onnx"), threads=1)


def fresh_rays(cam: dict, az_deg: float, el_deg: float, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The rays as hostd made them before the cache: every pixel's direction built, rotated and
    normalised for each pose."""
    centre = np.asarray(cam["centre"], np.float64)
    up = np.asarray(cam["up"], np.float64)
    az, el = math.radians(az_deg), math.radians(el_deg)
    eye = centre + cam["radius"] * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    fwd = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-6:
        right = np.cross(fwd, np.array([1.0, 0.0, 0.0]))
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    focal = 0.5 * width / math.tan(0.5 * math.radians(cam["fov_x_deg"]))
    ys, xs = np.meshgrid(np.arange(height, dtype=np.float32), np.arange(width, dtype=np.float32), indexing="ij")
    d_cam = np.stack([(xs + 0.5 - 0.5 * width) / focal, -(ys + 0.5 - 0.5 * height) / focal,
                      -np.ones_like(xs)], -1).reshape(-1, 3)
    d = d_cam @ np.stack([right, true_up, -fwd], axis=1).astype(np.float32).T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.broadcast_to(eye.astype(np.float32), d.shape), d


def slab_hits(lo, hi, near, far, o, d) -> np.ndarray:
    """The scene-box test as it was written first (reductions over the last axis)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < 1e-9, 1e-9, d)
        ta, tb = (lo - o) * inv, (hi - o) * inv
    t0 = np.maximum(np.minimum(ta, tb).max(-1), near)
    t1 = np.minimum(np.maximum(ta, tb).min(-1), far)
    return np.flatnonzero(t1 > t0)


@pytest.mark.parametrize("az, el, size", [(0.0, 30.0, (160, 120)), (137.5, -20.0, (160, 120)),
                                          (-400.0, 89.0, (64, 48)), (10.0, 0.0, (33, 17))])
def test_cached_rays_equal_freshly_made_rays(renderer, az, el, size):
    o, d = renderer.rays(az, el, *size)
    o_ref, d_ref = fresh_rays(CAMERA, az, el, *size)
    assert o.shape == d.shape == (size[0] * size[1], 3) and o.dtype == d.dtype == np.float32
    np.testing.assert_allclose(o, o_ref, atol=1e-6)
    np.testing.assert_allclose(d, d_ref, atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)


def test_directions_are_made_once_per_size_and_cannot_be_written(renderer):
    first = renderer.directions(40, 30)
    renderer.rays(50.0, 10.0, 40, 30)
    assert renderer.directions(40, 30) is first
    assert renderer.directions(30, 40) is not first
    with pytest.raises(ValueError):
        first[0, 0] = 1.0


def test_the_box_cull_keeps_the_rays_the_slab_test_keeps(renderer):
    rng = np.random.default_rng(3)
    eye = np.array([0.9, -0.7, 0.2], np.float32)
    d = rng.normal(size=(4000, 3)).astype(np.float32)
    d[:50, 0] = 0.0  # parallel to a slab: inside it for |y|, |z| only
    d[50:100, 1:] = 0.0
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    got = renderer._hits(eye, d)
    want = slab_hits(renderer.lo, renderer.hi, renderer.near, renderer.far, np.broadcast_to(eye, d.shape), d)
    assert 0 < len(got) < len(d)
    np.testing.assert_array_equal(got, want)


def test_a_frame_is_the_graph_where_rays_hit_the_box_and_background_elsewhere(renderer):
    stages = Stages()
    img, seconds = renderer.frame(20.0, 25.0, 64, 48, stages)
    o, d = renderer.rays(20.0, 25.0, 64, 48)
    hit = np.zeros(len(d), bool)
    hit[renderer._hits(o[0], d)] = True
    assert 0 < hit.sum() < len(d)  # the box fills part of the view
    want = np.where(hit[:, None], np.abs(d), np.asarray(BACKGROUND, np.float32))
    want = np.clip(np.rint(want * 255), 0, 255).astype(np.uint8).reshape(48, 64, 3)
    np.testing.assert_array_equal(img, want)
    assert seconds >= 0 and list(stages.wall) == ["rays", "cull", "graph", "compose"]
    assert all(len(v) == 2 and v[0] >= 0 and v[1] >= 0 for v in stages.as_dict().values())


@pytest.mark.parametrize("az, el", [(200.0, 10.0), (60.0, 40.0), (-90.0, -30.0)])
def test_the_coarse_pass_then_its_neighbours_give_the_one_pass_frame_from_fewer_rays(tmp_path, az, el):
    """Where the first pass (every 4th pixel of every 4th row) met only misses, the graph is
    not run, and the frame is still the one-pass frame to the bit."""
    path = write_graph(tmp_path / "raymarcher.onnx", sphere=0.3)
    one, two = Renderer(path, coarse=1), Renderer(path)
    assert two.coarse == 4
    s1, s2 = Stages(), Stages()
    img1, _ = one.frame(az, el, 160, 120, s1)
    img2, _ = two.frame(az, el, 160, 120, s2)
    o, d = one.rays(az, el, 160, 120)
    hits = len(one._hits(o[0], d))
    shown = (img1 != np.clip(np.rint(np.asarray(BACKGROUND) * 255), 0, 255)).any(-1).mean()
    assert 0.5 * hits / len(d) > shown > 0.02  # the ball fills part of the box's part of the view
    np.testing.assert_array_equal(img2, img1)
    assert s1.rays == hits and s2.rays < 0.8 * hits
    assert list(s2.wall) == ["rays", "cull", "graph", "compose"]


def test_a_pixel_next_to_what_the_coarse_pass_found_is_rendered(tmp_path):
    """An object narrower than the stride is kept when a first-pass pixel lies on it; blocks
    away from every first-pass hit are background without the graph seeing them."""
    path = write_graph(tmp_path / "raymarcher.onnx", sphere=0.3)
    r = Renderer(path, coarse=4)
    first, block = r.grid(64, 48)
    assert first.shape == (12, 16) and block.reshape(48, 64)[5, 9] == 1 * 16 + 2
    rgb = np.empty((64 * 48, 3), np.float32)
    rgb[:] = r.background
    rgb[first[3, 5]] = 0.5  # one first-pass pixel on the object
    first_in = np.ones(first.shape, bool)
    todo = r._second_pass(rgb, first, first_in, block, np.ones(64 * 48, bool)).reshape(-1)
    rows, cols = np.divmod(todo, 64)
    # blocks (2..4, 4..6) of 4 x 4 pixels, less the 9 first-pass pixels among them
    assert rows.min() == 8 and rows.max() == 19 and cols.min() == 16 and cols.max() == 27
    assert len(todo) == 12 * 12 - 9


def test_the_session_is_made_with_the_threads_asked_for_and_no_spinning(tmp_path):
    path = write_graph(tmp_path / "raymarcher.onnx")
    for threads in (1, 2):
        opts = Renderer(path, threads=threads).session.get_session_options()
        assert opts.intra_op_num_threads == threads and opts.inter_op_num_threads == 1
        assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    run = tmp_path / "run"
    (run / "onnx").mkdir(parents=True)
    write_graph(run / "onnx" / "raymarcher.onnx")
    got = Previews(1).get(run, "raymarcher").session.get_session_options()
    assert got.intra_op_num_threads == 1
    assert Previews().get(run, "raymarcher").session.get_session_options().intra_op_num_threads == 2
    for bad in (0, 65, 1.5, True, "2"):
        with pytest.raises(PreviewError, match="preview threads must be a whole number 1-64"):
            Previews(bad)


@pytest.mark.parametrize("text, words", [
    ("[http]\npreview_threads = 0\n", "http.preview_threads 0 must be 1-64"),
    ("[http]\npreview_threads = 100\n", "http.preview_threads 100 must be 1-64"),
    ("[http]\npreview_threads = \"two\"\n", "http.preview_threads: must be a number"),
    ("[http]\npreview_thread = 2\n", "http.preview_thread: unknown setting"),
])
def test_a_bad_preview_threads_setting_is_refused_by_name(tmp_path, text, words):
    path = tmp_path / "hostd.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=words):
        load(path, tmp_path)


def test_the_preview_threads_setting_reaches_hostd_s_config(tmp_path):
    path = tmp_path / "hostd.toml"
    path.write_text("[http]\npreview_threads = 1\n")
    assert load(path, tmp_path).http.preview_threads == 1
    assert load(None, tmp_path / "bare").http.preview_threads == 2


def test_the_optimised_graph_is_cached_reused_and_replaced_when_the_onnx_file_changes(tmp_path):
    path = write_graph(tmp_path / "raymarcher.onnx")
    cache = tmp_path / "cache"
    o = np.zeros((5, 3), np.float32)
    d = np.linspace(-1, 1, 15, dtype=np.float32).reshape(5, 3)

    def rgb(session):
        return session.run(["rgb"], {"origins": o, "directions": d})[0]

    session, how = open_session(path, 1, cache)
    assert how == "optimised, cached"
    files = sorted(p.name for p in cache.iterdir())
    assert len(files) == 2 and files[0].endswith(".json") and files[1].endswith(".onnx")
    stamp = (cache / files[1]).stat().st_mtime_ns
    np.testing.assert_array_equal(rgb(session), np.abs(d))
    again, how = open_session(path, 1, cache)
    assert how == "cached" and (cache / files[1]).stat().st_mtime_ns == stamp
    assert again.get_session_options().graph_optimization_level.name == "ORT_DISABLE_ALL"
    np.testing.assert_array_equal(rgb(again), np.abs(d))
    r = Renderer(path, cache_dir=cache)  # the cached graph keeps the preview metadata
    assert r.opened == "cached" and r.camera == CAMERA
    write_graph(path, scale=2.0)  # the run exported again
    changed, how = open_session(path, 1, cache)
    assert how == "optimised, cached"
    assert sorted(p.name for p in cache.iterdir()) == files  # replaced, not added
    np.testing.assert_array_equal(rgb(changed), 2.0 * np.abs(d))
    assert open_session(path, 1, cache)[1] == "cached"
    (cache / files[1]).write_bytes(b"not onnx")  # a damaged cache is optimised again
    session, how = open_session(path, 1, cache)
    assert how == "optimised, cached"
    np.testing.assert_array_equal(rgb(session), 2.0 * np.abs(d))
    assert open_session(path, 1, cache)[1] == "cached"


def test_a_cache_folder_that_cannot_be_made_is_passed_over(tmp_path):
    path = write_graph(tmp_path / "raymarcher.onnx")
    (tmp_path / "file").write_text("")
    session, how = open_session(path, 1, tmp_path / "file" / "cache")
    assert how == "optimised"
    assert session.run(["rgb"], {"origins": np.zeros((1, 3), np.float32),
                                 "directions": np.ones((1, 3), np.float32)})[0].tolist() == [[1, 1, 1]]


def test_a_stale_view_is_dropped_for_the_newer_one():
    worker = Worker()
    try:
        gate, started = threading.Event(), threading.Event()

        def busy():
            started.set()
            gate.wait(10)
            return "busy"

        first = worker.submit("page", busy)
        assert started.wait(10)
        stale = worker.submit("page", lambda: "stale")
        other = worker.submit("other page", lambda: "other")
        newest = worker.submit("page", lambda: "newest")
        assert stale.cancelled()
        gate.set()
        assert first.result(10) == "busy"
        assert newest.result(10) == "newest" and other.result(10) == "other"
        # An error goes to its client's future and the worker goes on.
        failed = worker.submit("page", lambda: (_ for _ in ()).throw(PreviewError("no graph")))
        with pytest.raises(PreviewError, match="no graph"):
            failed.result(10)
        assert worker.submit("page", lambda: 7).result(10) == 7
    finally:
        worker.close()
    with pytest.raises(PreviewError, match="stopped"):
        worker.submit("page", lambda: 1)


def test_the_next_view_is_taken_before_the_client_hears_of_this_one():
    """With two views in flight the page asks for a third when a frame lands; had the second
    not started by then, the third would replace it and the pipeline would stall for a frame."""
    worker = Worker()
    try:
        gate, started = threading.Event(), threading.Event()
        first = worker.submit("page", lambda: (started.set(), gate.wait(10)))
        assert started.wait(10)
        second = worker.submit("page", lambda: "second")
        seen: list[bool] = []
        first.add_done_callback(lambda f: seen.append(second.running() or second.done()))
        gate.set()
        assert second.result(10) == "second"
        assert seen == [True] and not second.cancelled()
    finally:
        worker.close()


def test_a_view_sent_to_an_idle_worker_is_not_replaced_by_the_one_right_after():
    """The page sends its two views in flight back to back; on a loaded machine the worker's
    thread may not have woken for the first when the second comes. Holding the worker's lock
    across both submits makes that moment certain: the first must still be rendered."""
    worker = Worker()
    try:
        with worker._cond:  # the worker's thread cannot take anything meanwhile
            first = worker.submit("page", lambda: "first")
            second = worker.submit("page", lambda: "second")
        assert first.result(10) == "first" and second.result(10) == "second"
        assert not first.cancelled()
        third = worker.submit("page", lambda: "third")  # idle again after both
        assert third.result(10) == "third"
    finally:
        worker.close()


def test_a_gone_client_s_waiting_view_is_forgotten_and_close_cancels_the_rest():
    worker = Worker()
    gate = threading.Event()
    worker.submit("a", lambda: gate.wait(10))
    waiting = worker.submit("b", lambda: "b")
    left = worker.submit("c", lambda: "c")
    worker.drop("b")
    assert waiting.cancelled()
    gate.set()
    assert left.result(10) == "c"
    blocked = threading.Event()
    worker.submit("a", lambda: blocked.wait(10))
    pending = worker.submit("d", lambda: "d")
    blocked.set()
    worker.close()
    assert pending.cancelled() or pending.result(0) == "d"


def test_the_page_s_listener_turns_nagle_off_on_what_it_accepts():
    sock = listen_socket("127.0.0.1", 0)
    port = sock.getsockname()[1]
    nodelay: list[int] = []

    async def main() -> None:
        accepted = asyncio.Event()

        def serve(reader, writer):
            nodelay.append(writer.get_extra_info("socket").getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
            writer.close()
            accepted.set()

        server = await asyncio.start_server(serve, sock=sock)
        async with server:
            _, writer = await asyncio.open_connection("127.0.0.1", port)
            await asyncio.wait_for(accepted.wait(), 10)
            writer.close()

    asyncio.run(main())
    assert nodelay and nodelay[0] != 0


def test_a_port_in_use_is_named():
    taken = listen_socket("127.0.0.1", 0)
    try:
        with pytest.raises(HostdError, match=f"cannot listen on 127.0.0.1:{taken.getsockname()[1]}"):
            listen_socket("127.0.0.1", taken.getsockname()[1])
    finally:
        taken.close()


def test_a_view_request_s_seq_is_checked():
    assert _view_request('{"az": 5, "seq": 12}')["seq"] == 12
    assert _view_request('{"az": 5}')["seq"] == 0
    for bad in ('{"seq": -1}', '{"seq": 1.5}', '{"seq": true}', '{"seq": "3"}'):
        with pytest.raises(WebError, match="seq must be a whole number") as info:
            _view_request(bad)
        assert info.value.code == "E_FIELD"
