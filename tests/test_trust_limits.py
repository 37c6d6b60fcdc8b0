"""Inputs and stores that would exhaust the machine are refused before the work, with one line naming
the input and the size (issue 40, finding 8). Every input here is tiny: headers that state a huge
frame, a thin strip, a memory figure patched to a known value; nothing huge is ever allocated."""
from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from depthsync_flows import cli
from depthsync_flows.cli import common as C
from depthsync_flows.cli.common import UsageError
from depthsync_tasks.inputs import InputError, open_input
from depthsync_tasks.inputs import base as B
from depthsync_tasks.inputs import check_input as check_frames

GiB = 2**30


def _png_header(path, width: int, height: int) -> None:
    """A PNG that states ``width x height`` RGB and holds no pixel data: signature, IHDR, IEND."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))


@pytest.fixture
def memory(monkeypatch):
    """The memory a run sees as available, fixed at 8 GiB."""
    from depthsync_flows import resolution

    monkeypatch.setattr(resolution, "available_memory", lambda: 8 * GiB)
    return 8 * GiB


# (b) ------------------------------------------------------------------------------------------------
def test_a_png_header_stating_60000x60000_is_refused_at_the_header_check(tmp_path):
    folder = tmp_path / "huge"
    folder.mkdir()
    _png_header(folder / "0000.png", 60000, 60000)
    with pytest.raises(InputError) as exc:
        check_frames(folder)
    msg = str(exc.value)
    assert "0000.png" in msg and "60000x60000" in msg and "MAX_FRAME_PIXELS" in msg and "\n" not in msg


def test_a_frame_at_the_pixel_limit_passes_the_header_check(tmp_path):
    folder = tmp_path / "ok"
    folder.mkdir()
    _png_header(folder / "0000.png", B.MAX_FRAME_PIXELS // 8192, 8192)
    assert check_frames(folder) == []


def test_the_run_refuses_a_huge_header_with_one_line_and_exit_2(tmp_path, capsys):
    folder = tmp_path / "huge"
    folder.mkdir()
    _png_header(folder / "0000.png", 60000, 60000)
    rc = cli.main(["run", str(folder), "--store", str(tmp_path / "s.zarr")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("depthsync: error: ") and "60000x60000" in err[0], err


# (a) ------------------------------------------------------------------------------------------------
def _strip(tmp_path, h: int, w: int):
    folder = tmp_path / f"strip{h}x{w}"
    folder.mkdir()
    cv2.imwrite(str(folder / "0000.png"), np.zeros((h, w, 3), np.uint8))
    return folder


def test_an_8x40000_input_without_resolution_is_refused_with_its_processing_size(tmp_path, memory):
    from depthsync_flows.settings import RunSettings

    folder = _strip(tmp_path, 8, 40000)
    settings = RunSettings(store=str(tmp_path / "s.zarr"), model={"kind": "model", "name": "depthsync-small",
                                                                   "options": {}})
    with pytest.raises(UsageError) as exc:
        C.check_input(str(folder), settings=settings)
    msg = str(exc.value)
    assert str(folder) in msg and "8x40000" in msg and "96x480000" in msg and "GiB" in msg, msg


def test_a_width_alone_takes_the_input_aspect_ratio_not_a_square(memory):
    from depthsync_flows import resolution
    from depthsync_flows.components import ComponentSpec

    model = {"kind": "model", "name": "depthsync-small", "options": {}}
    spec = ComponentSpec.from_dict(model)
    square = resolution.resolution_plan(spec, [None, 640], 16)
    tall = resolution.resolution_plan(spec, [None, 640], 16, native=(40000, 640))
    assert tall["hw"] == [40000, 640]
    assert tall["need_bytes"] == 16 * 40000 * 640 * resolution.DEFAULT_BYTES_PER_PIXEL > memory
    assert square["need_bytes"] < memory  # the square guess would have let it through
    with pytest.raises(UsageError, match=r"\(40000x640\) would be processed at 40000x640"):
        C.check_memory("tall", (40000, 640), [None, 640], model, 16)
    C.check_memory("small", (480, 640), [None, 640], model, 16)  # an ordinary input passes


# (c) ------------------------------------------------------------------------------------------------
def test_frames_are_resized_as_they_are_read_not_after_stacking(tmp_path, monkeypatch):
    folder = tmp_path / "frames"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(5):
        cv2.imwrite(str(folder / f"{k:04d}.png"), rng.integers(0, 256, (60, 80, 3), np.uint8))
    (folder / "intrinsics.txt").write_text("70 70 39.5 29.5\n")
    native = open_input(folder)
    stacked = []
    real = B._stack_same

    def spy(frames, files, what):
        stacked.extend(f.shape[:2] for f in frames)
        return real(frames, files, what)

    monkeypatch.setattr(B, "_stack_same", spy)
    got = open_input(folder, resolution=(15, 20))
    assert stacked and set(stacked) == {(15, 20)}  # no native-size frame was held for the stack
    want = np.stack([cv2.resize(f, (20, 15), interpolation=cv2.INTER_AREA) for f in native.frames])
    np.testing.assert_array_equal(got.frames, want)  # the same values as resizing after the read
    K = native.intrinsics
    np.testing.assert_allclose(got.intrinsics[0], [K[0, 0] / 4, 0, (K[0, 2] + 0.5) / 4 - 0.5])
    np.testing.assert_allclose(got.intrinsics[1], [0, K[1, 1] / 4, (K[1, 2] + 0.5) / 4 - 0.5])


def test_frames_of_different_native_sizes_are_still_refused_when_resized_on_read(tmp_path):
    folder = tmp_path / "mixed"
    folder.mkdir()
    cv2.imwrite(str(folder / "0000.png"), np.zeros((60, 80, 3), np.uint8))
    cv2.imwrite(str(folder / "0001.png"), np.zeros((30, 40, 3), np.uint8))  # same aspect, other size
    with pytest.raises(InputError, match="0001.png"):
        open_input(folder, resolution=(15, 20))


# (d) ------------------------------------------------------------------------------------------------
def test_an_export_whose_chunk_exceeds_memory_is_refused_before_allocating(tmp_path, memory):
    from depthsync_flows.export_request import ExportError
    from depthsync_flows.export_values import check_export_size

    # what a 2 MB crafted store states: 1000 frames of 20000x20000 (its chunks absent, read as fill)
    with pytest.raises(ExportError) as exc:
        check_export_size("clip", 1000, (20000, 20000), (20000, 20000), ["npz"], str(tmp_path / "out"))
    msg = str(exc.value)
    assert "'clip'" in msg and "20000x20000" in msg and "memory" in msg and "\n" not in msg
    check_export_size("clip", 1000, (480, 640), (96, 128), ["npz", "mp4"], str(tmp_path / "out"))


def test_an_export_whose_files_exceed_the_disk_is_refused(tmp_path, monkeypatch):
    from depthsync_flows import resolution
    from depthsync_flows.export_request import ExportError
    from depthsync_flows.export_values import check_export_size

    monkeypatch.setattr(resolution, "available_memory", lambda: 1 << 60)
    with pytest.raises(ExportError, match="on disk"):
        check_export_size("clip", 10**9, (480, 640), (96, 128), ["npz"], str(tmp_path / "a" / "b"))


# (a) in a collection without --strict -----------------------------------------------------------------
def test_a_collection_without_strict_bounds_every_input_and_runs_the_others(tmp_path, memory, monkeypatch, capsys):
    """Each input gets the bound; one that would not fit is a failed row naming it, the others go to the
    flow, and the command ends as a collection with failures does: the summary, one error line, exit 3."""
    import json

    from depthsync_flows import collection

    strip, ok, wide = _strip(tmp_path, 8, 40000), _strip(tmp_path, 48, 64), _strip(tmp_path, 16, 30000)
    broken = tmp_path / "broken.mp4"  # bad in another way: left to the flow, which reports it as before
    broken.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x13" * 4000)
    ran: list[list[str]] = []

    def flow(sources, settings, parallel=False, batch=0, ids=None, answer=True):  # the flow's part, stood in
        ran.append(list(sources))
        return [{**collection._row(s, v, None, 0.0, ""), "status": "completed", "error": None}
                for s, v in zip(sources, ids)]

    monkeypatch.setattr(collection, "collection_flow", flow)
    rc = cli.main(["collection", str(strip), str(ok), str(wide), str(broken), "--model", "depthsync-small", "--json",
                   "--store", str(tmp_path / "s.zarr")])
    out, err = capsys.readouterr()
    assert rc == 3, err
    assert ran == [[str(ok), str(broken)]]
    rows = json.loads(out)
    assert [r["source"] for r in rows] == [str(strip), str(ok), str(wide), str(broken)]  # the inputs' order
    assert [r["status"] for r in rows] == ["failed", "completed", "failed", "completed"]  # (the stand-in flow)
    assert "8x40000" in rows[0]["error"] and "96x480000" in rows[0]["error"] and "GiB" in rows[0]["error"]
    assert "16x30000" in rows[2]["error"]
    last = err.strip().splitlines()[-1]
    assert last.startswith("depthsync: error: 2 of 4 videos failed: ") and str(strip) in last and str(wide) in last
    assert "Traceback" not in err

    ran.clear()  # nothing that fits: no flow at all
    assert cli.main(["collection", str(strip), "--model", "depthsync-small", "--store", str(tmp_path / "s.zarr")]) == 3
    assert ran == []


def test_the_collection_bound_reads_no_frame_whose_header_is_too_large(tmp_path, memory):
    """``memory_refusal`` runs the header check before it reads a frame: a 60000x60000 header is refused by
    its header (this PNG holds no pixels, so a read would fail, not allocate); another bad input is left
    to the flow (None)."""
    from depthsync_flows.settings import RunSettings

    huge = tmp_path / "huge"
    huge.mkdir()
    _png_header(huge / "0000.png", 60000, 60000)
    settings = RunSettings(store=str(tmp_path / "s.zarr"), model={"kind": "model", "name": "depthsync-small",
                                                                   "options": {}})
    why = C.memory_refusal(str(huge), settings)
    assert why is not None and "60000x60000" in why and "MAX_FRAME_PIXELS" in why and "\n" not in why
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x13" * 4000)
    assert C.memory_refusal(str(broken), settings) is None
    assert C.memory_refusal(str(_strip(tmp_path, 48, 64)), settings) is None
