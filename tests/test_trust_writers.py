"""Writers of a video's nodes outside a run (issue 40): an export and the upsample after a run hold the
video's lock as a run does, so a run or prune of the video and they never overlap; the tracks task
reads a video file's window once (seeking), not from frame 0 for every window; a SIGKILL's leftovers
(zarr's ``*.partial`` temporaries, bare folders) are removed by prune and by the next writer."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from conftest import SMALL, finished_baseline, small_settings
from depthsync_flows import export as E
from depthsync_flows import tasks
from depthsync_storage import DepthStore, VideoInUse, layout


@pytest.fixture(scope="module")
def stitched(decoded_store, tmp_path_factory):
    """A copy of the decoded store with a finished baseline run (3 windows, stitched)."""
    dst = tmp_path_factory.mktemp("writers") / "store.zarr"
    s, st = finished_baseline(decoded_store, dst)
    d = decoded_store
    return {"store": str(dst), "video": d["video_id"], "path": st["path"]}


def _upsampled(d) -> list[str]:
    return DepthStore.open(d["store"]).video(d["video"]).children(layout.UPSAMPLED)


@pytest.mark.parametrize("how", ["export", "upsample"])
def test_export_and_upsample_stop_at_once_on_a_held_lock(stitched, tmp_path, monkeypatch, how):
    """With DEPTHSYNC_LOCK_TIMEOUT=0 and the video's lock held elsewhere (a run or prune), an export or
    the run's upsample stops with the one-line "in use" error and writes nothing."""
    monkeypatch.setenv("DEPTHSYNC_LOCK_TIMEOUT", "0")
    before = _upsampled(stitched)
    out = tmp_path / "out"
    with DepthStore.open(stitched["store"]).lock_video(stitched["video"]):
        with pytest.raises(VideoInUse, match=r"is in use by process \d+") as exc:
            if how == "export":
                E.export(stitched["store"], ["npz"], str(out), output_resolution=(96, 96))
            else:
                E.upsample_to(stitched["store"], stitched["video"], stitched["path"], (96, 96))
    assert "\n" not in str(exc.value)
    assert _upsampled(stitched) == before and not (out.exists() and any(out.iterdir()))


def test_export_waits_for_the_lock_then_writes(stitched, tmp_path, monkeypatch):
    """Without a timeout the export waits while another holder has the video and writes after it lets go."""
    monkeypatch.delenv("DEPTHSYNC_LOCK_TIMEOUT", raising=False)
    out, result, released = tmp_path / "out", {}, {}

    def export():
        result["rec"] = E.export(stitched["store"], ["npz"], str(out), output_resolution=(80, 80))
        result["at"] = time.monotonic()

    with DepthStore.open(stitched["store"]).lock_video(stitched["video"]):
        t = threading.Thread(target=export)
        t.start()
        time.sleep(2.0)
        assert t.is_alive() and not (out.exists() and any(out.iterdir()))  # waiting, nothing written
        released["at"] = time.monotonic()
    t.join(120)
    assert result["at"] >= released["at"] and np.load(result["rec"][0]["files"]["npz"])["depth"].shape[1:] == (80, 80)


# ---------------------------------------------------------------------- a SIGKILL's leftovers
def _plant_leftovers(store: str, vid: str, tracks_set: str) -> list[str]:
    """What a writer killed mid-write leaves in a local store: Zarr's ``*.partial`` temporaries (of a
    group's metadata, of a chunk) and folders without metadata (a node never created, one left empty)."""
    import os

    base = os.path.join(store, vid)
    chunk_dir = next(r for r, _, fs in os.walk(os.path.join(base, layout.TRACKS, tracks_set, "w000", "points"))
                     if "zarr.json" not in fs and fs)
    planted = [os.path.join(base, layout.TRACKS, tracks_set, "zarr.0123456789abcdef0123456789abcdef.partial"),
               os.path.join(chunk_dir, "0.fedcba9876543210fedcba9876543210.partial"),
               os.path.join(base, layout.TRACKS, tracks_set, "w017", "zarr.00112233445566778899aabbccddeeff.partial")]
    for p in planted:
        os.makedirs(os.path.dirname(p), exist_ok=True)
        with open(p, "wb") as f:
            f.write(b"\0" * 100)
    os.makedirs(os.path.join(base, layout.NORMALS, "bare-folder"))
    return planted + [os.path.join(base, layout.TRACKS, tracks_set, "w017"), os.path.join(base, layout.NORMALS,
                                                                                          "bare-folder")]


def _walk(store: str) -> None:
    import zarr

    list(zarr.open_group(store, mode="r").members(max_depth=None))


def test_prune_removes_a_kills_leftovers_and_nothing_else(store_copy):
    import os
    import warnings

    from depthsync_flows.prune import prune
    from zarr.errors import ZarrUserWarning

    d = store_copy
    v = DepthStore.open(d["store"]).video(d["video_id"])
    points = {i: v.read(f"{t['path']}/points") for i, t in enumerate(d["tracks"])}
    planted = _plant_leftovers(d["store"], d["video_id"], d["tracks_set"])
    with pytest.warns(ZarrUserWarning, match="not recognized as a component"):
        _walk(d["store"])
    plan = prune(d["store"])
    base = os.path.join(d["store"], d["video_id"])
    # the two temporaries in nodes, the folder without metadata (whole, with its temporary), the empty one
    expected = {os.path.relpath(p, base) for p in (planted[0], planted[1], planted[3], planted[4])}
    assert {r["path"] for r in plan["would_remove"] if r["why"] == "leftover"} == expected
    assert all(os.path.exists(p) for p in planted)  # a dry run removes nothing
    lines: list[str] = []
    out = prune(d["store"], apply=True, log=lines.append)
    assert {r["path"] for r in out["removed"] if r["why"] == "leftover"} == expected
    assert any("(leftover)" in ln for ln in lines)
    assert not any(os.path.exists(p) for p in planted)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ZarrUserWarning)
        _walk(d["store"])
    v = DepthStore.open(d["store"]).video(d["video_id"])
    for i, t in enumerate(d["tracks"]):  # the chunk folders and the finished nodes are kept
        assert v.record(t["path"]) is not None
        np.testing.assert_array_equal(v.read(f"{t['path']}/points"), points[i])


def test_the_next_writer_of_a_node_removes_the_leftovers_inside_it(store_copy):
    import os

    d = store_copy
    v = DepthStore.open(d["store"]).video(d["video_id"])
    path = d["tracks"][1]["path"]
    v.invalidate(path)  # a run killed while it rewrote window 1
    node = os.path.join(d["store"], d["video_id"], path)
    left = [os.path.join(node, "zarr.0123456789abcdef0123456789abcdef.partial"), os.path.join(node, "stale")]
    open(left[0], "wb").close()
    os.makedirs(left[1])
    ref = tasks.track_window.fn(d["settings"], d["video_id"], d["tracks_set"], 1, d["windows"][1], d["frames"])
    assert not ref["cached"] and not any(os.path.exists(p) for p in left)


# ---------------------------------------------------------------------- track reads of a video file
def _moving_texture_video(path, n: int, hw: tuple[int, int]) -> None:
    """An mp4 of ``n`` frames: a smooth random texture sliding one pixel a frame (trackable)."""
    import av
    import cv2

    h, w = hw
    rng = np.random.default_rng(5)
    big = cv2.GaussianBlur(rng.integers(0, 255, (h + 8, w + n + 8, 3), dtype=np.uint8), (0, 0), 2.0)
    c = av.open(str(path), "w")
    s = c.add_stream("mpeg4", rate=30)
    s.width, s.height, s.pix_fmt = w, h, "yuv420p"
    for i in range(n):
        for p in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(big[4:4 + h, i:i + w]), format="rgb24")):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
    c.close()


class _CountingContainer:
    """An ``av`` input container whose ``decode`` counts the frames it gives."""

    def __init__(self, container, counter: list[int]):
        self._c, self._n = container, counter

    def __enter__(self):
        self._c.__enter__()
        return self

    def __exit__(self, *exc):
        return self._c.__exit__(*exc)

    def __getattr__(self, name):
        return getattr(self._c, name)

    def decode(self, *args, **kwargs):
        for frame in self._c.decode(*args, **kwargs):
            self._n[0] += 1
            yield frame


def test_native_tracks_of_a_video_decode_it_about_once(tmp_path, monkeypatch):
    """The tracks task at the input's resolution reads each window from the video file: 20 windows
    decode the file about once in all (they decoded it from frame 0 for every window: ~10x), and
    the frames are those of one full decode."""
    import av
    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.method.windows import plan_windows

    n, native = 12 + 19 * (SMALL["window"] - SMALL["overlap"]), (128, 128)
    src = tmp_path / "clip.mp4"
    _moving_texture_video(src, n, native)
    store = tmp_path / "store.zarr"
    s = small_settings(store, resolution=[64, 64], tracker={"kind": "tracker", "name": "dis", "options": {}},
                       track_resolution="native")
    vid = DepthStore.open(store).claim_video("clip", str(src))
    frames = tasks.decode_frames.fn(s.to_dict(), str(src), vid)
    windows = plan_windows(frames["frames"], SMALL["window"], SMALL["overlap"])
    assert frames["frames"] == n and len(windows) == 20
    tset = tasks.tracks_key(s, frames, windows)
    decoded, real_open = [0], av.open
    monkeypatch.setattr(av, "open", lambda *a, **k: _CountingContainer(real_open(*a, **k), decoded))
    for i, w in enumerate(windows):
        ref = tasks.track_window.fn(s.to_dict(), vid, tset, i, w, frames, str(src))
        assert not ref["cached"] and ref["points"] > 0
    ratio = decoded[0] / n
    print(f"native tracks of {len(windows)} windows: {decoded[0]} frames decoded for a {n}-frame video ({ratio:.2f}x)")
    assert ratio <= 1.5, ratio
    monkeypatch.setattr(av, "open", real_open)
    full = open_input(src).frames
    lazy = open_input(src, lazy=True).frames
    # in order, inside the last range, on from it, back, to the end, ahead
    for a, b in [(0, 12), (8, 20), (16, 28), (20, 24), (22, 36), (3, 9), (150, n), (40, 52), (60, 61)]:
        np.testing.assert_array_equal(lazy[a:b], full[a:b])
