"""The preview's pieces inside hostd: rays from the per-size direction cache, the scene-box cull,
a frame composed from a real onnxruntime session, the one-thread worker that drops stale views,
and the page's listening socket (Nagle off on what it accepts).

The graph is a tiny ONNX file written here with onnx's helpers (rgb = |directions|, depth =
the sum of the origins), carrying the `arcscan` metadata the exported previews have.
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

from hostd.errors import HostdError
from hostd.web import WebError, _view_request, listen_socket
from hostd.web.preview import PreviewError, Renderer, Stages, Worker

CAMERA = {"centre": [0.1, -0.2, 0.05], "radius": 3.0, "fov_x_deg": 50.0, "elevation_deg": 30.0,
          "up": [0.0, 0.0, 1.0]}
BOX = {"aabb_min": [-0.5, -0.5, -0.5], "aabb_max": [0.5, 0.5, 0.5]}
BACKGROUND = [0.2, 0.4, 0.6]


@pytest.fixture(scope="module")
def renderer(tmp_path_factory) -> Renderer:
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["n_rays", 3]) for n in ("origins", "directions")]
    outputs = [helper.make_tensor_value_info("rgb", TensorProto.FLOAT, ["n_rays", 3]),
               helper.make_tensor_value_info("depth", TensorProto.FLOAT, ["n_rays"])]
    nodes = [helper.make_node("Abs", ["directions"], ["rgb"]),
             helper.make_node("ReduceSum", ["origins"], ["depth"], keepdims=0, axes=[1])]
    model = helper.make_model(helper.make_graph(nodes, "preview", inputs, outputs),
                              opset_imports=[helper.make_opsetid("", 11)])
    model.ir_version = 7
    meta = {"format": 1, "camera": CAMERA, "scene_box": BOX, "near": 0.5, "far": 6.0, "background": BACKGROUND}
    helper.set_model_props(model, {"arcscan": json.dumps(meta)})
    path = tmp_path_factory.mktemp("onnx") / "raymarcher.onnx"
    onnx.save(model, str(path))
    return Renderer(path, threads=1)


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
