"""Datasets crafted to exhaust a reader: a small PNG that declares a huge image (a decompression
bomb), an oversized or deeply nested transforms.json. Both readers of a dataset (hostd's and
radiance's) must refuse them with a message naming the file, before decoding or parsing them."""

from __future__ import annotations

import functools
import json
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np
import pytest

from hostd.dataset import MAX_JSON_BYTES, DatasetError, DatasetWriter, load_dataset
from hostd.geometry import RigGeometry, camera_to_world
from radiance.data import loader as radiance_loader
from radiance.errors import RadianceError

ROOT = Path(__file__).resolve().parents[2]
BOMB_SIDE = 12000  # 144 Mpx of grey: 144 MB once decoded, ~140 kB as a file


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


@functools.lru_cache(maxsize=None)
def bomb_png(side: int = BOMB_SIDE) -> bytes:
    """A valid greyscale PNG of side x side zeros, compressed row by row so that making it never
    holds the image in memory."""
    z = zlib.compressobj(9)
    row = bytes(side + 1)  # filter byte 0, then the pixels
    idat = b"".join(z.compress(row) for _ in range(side)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def write_bomb_png(path: Path, side: int = BOMB_SIDE) -> Path:
    path.write_bytes(bomb_png(side))
    return path


def _small_dataset(folder: Path, n: int = 3) -> Path:
    """A real hostd dataset of n 16x12 frames; returns the image of frame 1."""
    from hostd.geometry import Intrinsics

    cam = Intrinsics(16, 12, 14.0, 14.0, 8.0, 6.0)
    writer = DatasetWriter.open(folder, cam)
    rng = np.random.default_rng(0)
    for i in range(n):
        writer.add_frame(rng.integers(0, 255, (12, 16, 3), dtype=np.uint8),
                         camera_to_world(20.0, 40.0 * i, RigGeometry()), arc=20.0, table=40.0 * i)
    writer.finish()
    return folder / writer.frames[1]["file_path"]


def test_a_png_declaring_a_huge_image_is_refused_by_hostd_before_it_is_decoded(tmp_path):
    image = _small_dataset(tmp_path / "scan")
    write_bomb_png(image)
    assert image.stat().st_size < 200_000
    with pytest.raises(DatasetError) as err:
        load_dataset(tmp_path / "scan")
    msg = str(err.value)
    assert msg.startswith(str(image)) and "12000x12000" in msg and "16x12" in msg and "before decoding" in msg


def test_a_png_declaring_a_huge_image_is_refused_by_radiance_before_it_is_decoded(tmp_path):
    image = _small_dataset(tmp_path / "scan")
    write_bomb_png(image)  # over the pixel cap
    with pytest.raises(RadianceError, match=r"frame_00001\.png: image declares 12000x12000 = 144000000 pixels, "
                                            r"over the limit of 100000000; refused before decoding it"):
        radiance_loader.load_dataset(tmp_path / "scan")
    write_bomb_png(image, 9000)  # under the cap, but not the dataset's size
    with pytest.raises(RadianceError, match=r"frame_00001\.png: image is 9000x9000 but the dataset says 16x12"):
        radiance_loader.load_dataset(tmp_path / "scan")


def test_radiance_refuses_a_bomb_whose_size_no_transforms_json_states(tmp_path):
    # Blender-style: no w/h in the JSON, so the first image's header sets the size; it is over the cap.
    write_bomb_png(tmp_path / "r_0.png")
    (tmp_path / "transforms.json").write_text(json.dumps({
        "camera_angle_x": 0.7, "frames": [{"file_path": "r_0", "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(RadianceError, match=r"r_0\.png: image declares 12000x12000 = 144000000 pixels, over the limit"):
        radiance_loader.load_dataset(tmp_path)


def test_a_transforms_json_stating_a_huge_image_is_refused(tmp_path):
    _small_dataset(tmp_path / "scan")
    path = tmp_path / "scan" / "transforms.json"
    doc = json.loads(path.read_text())
    doc["w"] = doc["h"] = BOMB_SIDE
    path.write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match=r"transforms\.json: 'w' x 'h' is 12000x12000 = 144000000 pixels, over"):
        load_dataset(tmp_path / "scan")
    with pytest.raises(RadianceError, match=r"says 12000x12000 = 144000000 pixels a view, over the limit"):
        radiance_loader.load_dataset(tmp_path / "scan")


MEASURE = textwrap.dedent("""
    import json, os, sys, threading, time
    from pathlib import Path
    from hostd.dataset import DatasetError, load_dataset
    from radiance.data.loader import load_dataset as radiance_load
    from radiance.errors import RadianceError
    from PIL import Image

    PAGE = os.sysconf("SC_PAGE_SIZE")

    def rss_mb():
        return int(Path("/proc/self/statm").read_text().split()[1]) * PAGE / 2**20

    def grew_mb(fn):
        # The most the resident memory rose above where it was while fn ran, sampled every ms
        # (the process's lifetime peak would hide it behind whatever importing torch touched).
        start, peak, done = rss_mb(), [0.0], threading.Event()
        def watch():
            while not done.is_set():
                peak[0] = max(peak[0], rss_mb() - start)
                time.sleep(0.001)
        watcher = threading.Thread(target=watch)
        watcher.start()
        try:
            fn()
        finally:
            peak[0] = max(peak[0], rss_mb() - start)
            done.set()
            watcher.join()
        return peak[0]

    folder, bomb, control = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3] == "1"
    out = {}
    for name, load, error in (("hostd", load_dataset, DatasetError), ("radiance", radiance_load, RadianceError)):
        caught = {}
        def attempt():
            try:
                load(folder)
            except error as exc:
                caught["error"] = str(exc)
        out[name] = {"grew_mb": grew_mb(attempt), **caught}
    if control:  # what decoding it costs: proves the measurement would see it
        Image.MAX_IMAGE_PIXELS = None
        def decode():
            with Image.open(bomb) as im:
                im.load()
                return im.size
        out["decoded"] = {"grew_mb": grew_mb(decode)}
    print(json.dumps(out))
""")


def test_refusing_a_bomb_costs_neither_reader_the_memory_of_decoding_it(tmp_path):
    image = _small_dataset(tmp_path / "scan")
    write_bomb_png(image)
    run = subprocess.run([sys.executable, "-c", MEASURE, str(tmp_path / "scan"), str(image), "1"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["decoded"]["grew_mb"] > 100, out  # decoding the bomb takes its 144 MB
    for reader in ("hostd", "radiance"):
        assert "12000x12000" in out[reader].get("error", ""), (reader, out)
        assert out[reader]["grew_mb"] < 20, out


def _oversized(path: Path) -> Path:
    with path.open("wb") as f:
        f.truncate(MAX_JSON_BYTES + 4096)  # sparse: no disk and no time to make
    return path


def test_an_oversized_transforms_json_is_refused_naming_its_size_and_the_limit(tmp_path):
    _small_dataset(tmp_path / "scan")
    path = _oversized(tmp_path / "scan" / "transforms.json")
    size = MAX_JSON_BYTES + 4096
    with pytest.raises(DatasetError) as err:
        load_dataset(tmp_path / "scan")
    assert str(err.value) == (f"{path}: file is {size} bytes, over the limit of {MAX_JSON_BYTES} bytes (32 MiB) "
                              f"for a dataset's JSON; not read")
    with pytest.raises(RadianceError, match=rf"transforms\.json: file is {size} bytes, over the limit of "
                                            rf"{MAX_JSON_BYTES} bytes \(32 MiB\)"):
        radiance_loader.load_dataset(tmp_path / "scan")
    # Resuming into the folder reads the same file: refused too, and nothing is written.
    from hostd.geometry import Intrinsics

    with pytest.raises(DatasetError, match="over the limit"):
        DatasetWriter.open(tmp_path / "scan", Intrinsics(16, 12, 14.0, 14.0, 8.0, 6.0))
    assert path.stat().st_size == size


def test_a_deeply_nested_transforms_json_is_a_clear_error_not_a_crash(tmp_path):
    _small_dataset(tmp_path / "scan")
    path = tmp_path / "scan" / "transforms.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(DatasetError, match=r"transforms\.json: malformed JSON: nested too deeply"):
        load_dataset(tmp_path / "scan")
    with pytest.raises(RadianceError, match=r"transforms\.json: not valid JSON \(nested too deeply\)"):
        radiance_loader.load_dataset(tmp_path / "scan")
