"""The Zarr layout: names, dims, chunks, codecs, attributes, completion records, plain readers."""
from __future__ import annotations

import json

import numpy as np
import pytest
import zarr
from depthsync_storage import DepthStore, StoreError, layout


def _video(tmp_path, name="clip.mp4"):
    store = DepthStore.open(tmp_path / "s.zarr")
    vid = store.claim_video(name, source=str(tmp_path / name), kind="video")
    return store, store.video(vid)


def test_sanitise_name():
    assert layout.sanitise_name("My Video (1).mp4") == "My_Video_1"
    assert layout.sanitise_name("/data/seq/") == "seq"
    assert layout.sanitise_name("???") == "video"
    assert layout.window_name(3) == "w003"
    with pytest.raises(ValueError, match="window index"):
        layout.window_name(-1)


def test_claim_video_is_stable_and_unique(tmp_path):
    store = DepthStore.open(tmp_path / "s.zarr")
    a = store.claim_video("scene.mp4", source="/x/a/scene.mp4")
    b = store.claim_video("scene.mp4", source="/x/b/scene.mp4")
    assert a == "scene" and b != a and b.startswith("scene-")
    # the same source gets its id back, also after reopening
    again = DepthStore.open(tmp_path / "s.zarr")
    assert again.claim_video("scene.mp4", source="/x/b/scene.mp4") == b
    assert again.video_ids() == sorted([a, b])
    # ids reserved by the caller are skipped
    c = again.claim_video("other", source="/o", taken={"other"})
    assert c.startswith("other-")


def test_array_layout_dims_chunks_codecs_attrs(tmp_path):
    store, v = _video(tmp_path)
    frames = np.random.default_rng(0).integers(0, 255, (5, 8, 6, 3), dtype=np.uint8)
    v.write_array(layout.FRAMES, frames, cache_key="k1", attrs={"input_hash": "abc"})
    arr = zarr.open_group(store.url)[f"{v.video_id}/frames"]
    assert arr.metadata.dimension_names == ("frame", "y", "x", "channel")
    assert arr.chunks == (1, 8, 6, 3)
    assert "zstd" in type(arr.compressors[0]).__name__.lower()
    assert arr.attrs["complete"] is True and arr.attrs["cache_key"] == "k1"
    assert arr.attrs["units"] == "8-bit sRGB" and arr.attrs["input_hash"] == "abc"
    np.testing.assert_array_equal(v.read("frames"), frames)
    # tracks: the frame axis is axis 1
    pts = np.zeros((4, 5, 2), np.float32)
    v.write_group("tracks/t1/w000", {"points": pts, "visible": np.ones((4, 5), bool)}, cache_key="kt")
    assert zarr.open_group(store.url)[f"{v.video_id}/tracks/t1/w000/points"].chunks == (4, 1, 2)
    with pytest.raises(ValueError, match="dimensions"):
        v.write_array("frames", np.zeros((2, 2)), cache_key="x")


def test_completion_record_is_written_last_and_checked(tmp_path, monkeypatch):
    _, v = _video(tmp_path)
    data = np.ones((3, 4, 4), np.float32)
    assert not v.is_complete("gt/depth", "k")
    v.write_array("gt/depth", data, cache_key="k")
    assert v.is_complete("gt/depth", "k")
    assert not v.is_complete("gt/depth", "other")  # a different key is as good as absent

    # a writer that dies after creating the array but before the record leaves it incomplete
    from depthsync_storage import store as store_mod

    def die(self, node, key, fields):
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(store_mod.VideoGroup, "_finish", die)
    with pytest.raises(KeyboardInterrupt):
        v.write_array("gt/depth", data * 2, cache_key="k2")
    monkeypatch.undo()
    assert v.record("gt/depth") is None and not v.is_complete("gt/depth", "k")
    # ... and the next writer overwrites it
    v.write_array("gt/depth", data * 3, cache_key="k2")
    assert v.is_complete("gt/depth", "k2")
    np.testing.assert_array_equal(v.read("gt/depth"), data * 3)


def test_group_record_and_record_only_groups(tmp_path):
    _, v = _video(tmp_path)
    v.write_group("metrics/m1", {}, cache_key="m1", attrs={"metrics": {"abs_rel": 0.1}})
    assert v.record("metrics/m1")["metrics"] == {"abs_rel": 0.1}
    v.write_group("normals/n1", {}, cache_key="n1", attrs={"available": False})
    assert v.is_complete("normals/n1", "n1")
    assert v.children("metrics") == ["m1"]
    # zero tracks is a valid result
    v.write_group(
        "tracks/t/w000", {"points": np.zeros((0, 4, 2), np.float32), "visible": np.zeros((0, 4), bool)}, cache_key="t"
    )
    assert v.read("tracks/t/w000/points").shape == (0, 4, 2)
    # a corrupt zarr.json reads as absent
    v.write_array("intrinsics", np.eye(3), cache_key="K")
    path = tmp_path / "s.zarr" / v.video_id / "intrinsics" / "zarr.json"
    path.write_text("{ not json")
    assert v.record("intrinsics") is None
    v.write_array("intrinsics", np.eye(3), cache_key="K")
    assert v.is_complete("intrinsics", "K")


def test_opens_in_plain_zarr_and_xarray(tmp_path):
    xr = pytest.importorskip("xarray")
    store, v = _video(tmp_path)
    frames = np.arange(4 * 6 * 5 * 3, dtype=np.uint8).reshape(4, 6, 5, 3)
    frames[0, 0, 0] = 0  # zeros must survive (fill value is not a mask)
    v.write_array("frames", frames, cache_key="f")
    v.write_array("intrinsics", np.eye(3), cache_key="K")
    depth = np.linspace(1, 2, 4 * 6 * 5, dtype=np.float32).reshape(4, 6, 5)
    v.write_group(
        "stitched/s1",
        {"disparity": 1 / depth, "depth": depth},
        cache_key="s1",
        attrs={"space": "disparity", "invariance": "affine", "conversion": {"shift": 0.0, "min_disparity": 0.01}},
        array_attrs={"depth": {"units": "relative depth"}},
    )
    g = zarr.open_group(str(tmp_path / "s.zarr"), mode="r")
    assert g[f"{v.video_id}/stitched/s1"].attrs["space"] == "disparity"
    ds = xr.open_zarr(str(tmp_path / "s.zarr"), group=v.video_id, consolidated=False)
    assert ds["frames"].dims == ("frame", "y", "x", "channel")
    assert ds["frames"].dtype == np.uint8
    np.testing.assert_array_equal(ds["frames"].values, frames)
    st = xr.open_zarr(str(tmp_path / "s.zarr"), group=f"{v.video_id}/stitched/s1", consolidated=False)
    np.testing.assert_allclose(st["depth"].values, depth)
    assert st.attrs["conversion"] == {"shift": 0.0, "min_disparity": 0.01}
    assert st["depth"].attrs["units"] == "relative depth"


def test_fsspec_url_store():
    store = DepthStore.open("memory://depthsync-test/s.zarr")
    vid = store.claim_video("a", source="memory-a")
    store.video(vid).write_array("frames", np.zeros((2, 3, 3, 3), np.uint8), cache_key="x")
    again = DepthStore.open("memory://depthsync-test/s.zarr", mode="r")
    assert again.video(vid).is_complete("frames", "x")


def test_open_errors_name_the_store(tmp_path):
    with pytest.raises(StoreError, match="no such folder"):
        DepthStore.open(tmp_path / "absent.zarr", mode="r")
    f = tmp_path / "file.zarr"
    f.write_text("x")
    with pytest.raises(StoreError, match="is a file"):
        DepthStore.open(f)
    with pytest.raises(StoreError, match="parent folder"):
        DepthStore.open(tmp_path / "no" / "such" / "s.zarr")
    store = DepthStore.open(tmp_path / "s.zarr")
    with pytest.raises(StoreError, match="no video 'x'"):
        store.video("x")
    assert json.loads(json.dumps(store.root.attrs.asdict()))["layout_version"] == layout.LAYOUT_VERSION


# ---------------------------------------------------------------------- records checked against the data
def _zarr_json(tmp_path, v, path):
    return tmp_path / "s.zarr" / v.video_id / path / "zarr.json"


def test_group_record_names_its_arrays_and_is_checked_on_read(tmp_path):
    store, v = _video(tmp_path)
    pts, vis = np.zeros((4, 5, 2), np.float32), np.ones((4, 5), bool)
    v.write_group("tracks/t/w000", {"points": pts, "visible": vis}, cache_key="k")
    rec = v.record("tracks/t/w000")
    assert rec["arrays"] == {"points": [4, 5, 2], "visible": [4, 5]}
    assert zarr.open_group(store.url)[f"{v.video_id}/tracks/t/w000/points"].attrs["writer"] == rec["writer"]
    # an array the record names is gone (its zarr.json deleted): the record is as good as absent
    _zarr_json(tmp_path, v, "tracks/t/w000/points").unlink()
    assert v.record("tracks/t/w000") is None and not v.is_complete("tracks/t/w000", "k")
    v.write_group("tracks/t/w000", {"points": pts, "visible": vis}, cache_key="k")
    assert v.is_complete("tracks/t/w000", "k")
    # an array of another size than recorded
    writer = v.record("tracks/t/w000")["writer"]
    g = zarr.open_group(store.url)[f"{v.video_id}/tracks/t/w000"]
    g.create_array("visible", shape=(3, 5), dtype=bool, overwrite=True, attributes={"writer": writer})
    assert v.record("tracks/t/w000") is None
    # an array rewritten by another writer (same shape) since the record was set
    v.write_group("tracks/t/w000", {"points": pts, "visible": vis}, cache_key="k")
    g.create_array("visible", shape=(4, 5), dtype=bool, overwrite=True, attributes={"writer": "someone-else"})
    assert v.record("tracks/t/w000") is None
    # a group record from before records listed their arrays (an older writer's, no 'arrays' or
    # 'writer'): checked against the arrays the layout puts there, so old stores keep answering
    v.write_group("tracks/t/w001", {"points": pts, "visible": vis}, cache_key="k1", attrs={"start": 0, "end": 5})
    node = zarr.open_group(store.url)[f"{v.video_id}/tracks/t/w001"]
    attrs = dict(node.attrs)
    attrs.pop("arrays"), attrs.pop("writer")
    node.attrs.clear()
    node.attrs.update(attrs)
    assert v.is_complete("tracks/t/w001", "k1")
    node.attrs.update({"end": 7})  # the arrays do not span the window the record claims
    assert v.record("tracks/t/w001") is None
    node.attrs.update({"end": 5})
    _zarr_json(tmp_path, v, "tracks/t/w001/visible").unlink()  # the broken state
    assert v.record("tracks/t/w001") is None
    v.write_group("windows/x/w000", {"latents": np.zeros((5, 2, 1, 1), np.float32)}, cache_key="w")
    node = zarr.open_group(store.url)[f"{v.video_id}/windows/x/w000"]
    node.attrs.update({"arrays": None})  # an old window record whose 'values' array is missing
    assert v.record("windows/x/w000") is None
    v.write_group("elsewhere/g", {"a": pts}, cache_key="e")
    zarr.open_group(store.url)[f"{v.video_id}/elsewhere/g"].attrs.update({"arrays": None})
    assert v.record("elsewhere/g") is None  # a place the layout does not know: absent
    # record-only groups stay complete
    v.write_group("metrics/m", {}, cache_key="m", attrs={"metrics": {}})
    assert v.is_complete("metrics/m", "m") and v.record("metrics/m")["arrays"] == {}


def test_array_record_requires_the_arrays_written_with_it(tmp_path):
    _, v = _video(tmp_path)
    v.write_array("intrinsics", np.eye(3), cache_key="d")
    arr = v.create_array("frames", (2, 4, 4, 3), np.uint8, cache_key="d")
    arr[...] = np.ones((2, 4, 4, 3), np.uint8)
    with pytest.raises(StoreError, match="requires 'gt/depth' under key d"):
        v.finish("frames", "d", requires=["gt/depth"])
    v.finish("frames", "d", requires=["intrinsics"])
    rec = v.record("frames")
    assert rec["shape"] == [2, 4, 4, 3] and rec["requires"] == {"intrinsics": "d"}
    _zarr_json(tmp_path, v, "intrinsics").unlink()
    assert v.record("frames") is None and not v.is_complete("frames", "d")


def test_finish_refuses_a_node_another_writer_replaced(tmp_path):
    store, v = _video(tmp_path)
    arr = v.create_array("frames", (2, 4, 4, 3), np.uint8, cache_key="d")
    other = store.video(v.video_id)
    other.create_array("frames", (2, 4, 4, 3), np.uint8, cache_key="d")  # a second writer, no lock
    arr[...] = np.ones((2, 4, 4, 3), np.uint8)
    with pytest.raises(StoreError, match="'frames' was replaced by another writer"):
        v.finish("frames", "d")
    assert v.record("frames") is None


def test_claim_video_reuses_a_bare_group_left_by_a_crash(tmp_path):
    store = DepthStore.open(tmp_path / "s.zarr")
    # a process died between creating the group and writing its attributes
    zarr.open_group(store.url, mode="a").create_group("scene")
    assert store.video_ids() == []
    vid = store.claim_video("scene.mp4", source="/x/scene.mp4")
    assert vid == "scene"
    assert store.video_ids() == ["scene"]
    assert sorted(n for n, _ in store.root.members()) == ["scene"]  # no suffixed group beside it
    assert store.video("scene").attrs["source"] == "/x/scene.mp4"
    # the state the old code left: a bare group and a suffixed group holding the source's results
    zarr.open_group(store.url, mode="a").create_group("other")
    suffixed = layout.disambiguate("other", "/x/other.mp4")
    zarr.open_group(store.url, mode="a").create_group(suffixed, attributes={"source": "/x/other.mp4"})
    assert store.claim_video("other.mp4", source="/x/other.mp4") == suffixed


_CLAIM = """
import sys, time
from depthsync_storage import DepthStore
start = float(sys.argv[2])
time.sleep(max(0.0, start - time.time()))
print(DepthStore.open(sys.argv[1]).claim_video("clip.mp4", source="/data/clip.mp4"))
"""


def test_claim_video_by_processes_at_once_gives_one_group(tmp_path):
    import subprocess
    import sys
    import time

    store = str(tmp_path / "s.zarr")
    DepthStore.open(store)
    start = time.time() + 3.0
    procs = [subprocess.Popen([sys.executable, "-c", _CLAIM, store, str(start)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(4)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    assert {o[0].strip() for o in outs} == {"clip"}
    again = DepthStore.open(store)
    assert again.video_ids() == ["clip"] and sorted(n for n, _ in again.root.members()) == ["clip"]


_HOLD = """
import sys, time
from depthsync_storage import DepthStore
store = DepthStore.open(sys.argv[1])
with store.lock_video("clip"):
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def _holder(store: str, seconds: float):
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", _HOLD, store, str(seconds)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    assert line.strip() == "held", p.stderr.read()[-2000:]
    return p


def test_video_lock_excludes_and_a_killed_holders_lock_is_recovered(tmp_path):
    import os
    import signal

    from depthsync_storage import VideoInUse

    store = DepthStore.open(tmp_path / "s.zarr")
    store.claim_video("clip.mp4", source="/data/clip.mp4")
    p = _holder(store.url, 120)
    try:
        assert store.video_in_use("clip")
        # stop at once: one line naming the video, the process and since when
        with pytest.raises(VideoInUse, match=rf"video 'clip' in store .* is in use by process {p.pid} since \d{{4}}-"):
            with store.lock_video("clip", timeout=0):
                pass
        waits: list[str] = []
        with pytest.raises(VideoInUse):
            with store.lock_video("clip", timeout=0.5, on_wait=waits.append):
                pass
        assert len(waits) == 1 and f"waiting for process {p.pid}" in waits[0]
        os.kill(p.pid, signal.SIGKILL)  # the holder dies holding the lock
        p.wait(timeout=30)
        with store.lock_video("clip", timeout=5):
            holder = store.video_lock("clip").holder()
            assert holder["pid"] == os.getpid()
            assert store.video_in_use("clip")  # another lock object (another run) would wait
        assert not store.video_in_use("clip")
    finally:
        if p.poll() is None:
            p.kill()
        p.communicate()


def test_video_lock_waits_for_the_holder(tmp_path):
    import time

    store = DepthStore.open(tmp_path / "s.zarr")
    p = _holder(store.url, 1.5)
    waits: list[str] = []
    t0 = time.monotonic()
    with store.lock_video("clip", timeout=60, on_wait=waits.append):
        assert p.wait(timeout=30) == 0  # the holder has finished before the lock is ours
    assert waits and f"waiting for process {p.pid}" in waits[0] and time.monotonic() - t0 > 0.3
    p.communicate()


def test_object_stores_have_no_lock():
    store = DepthStore.open("memory://depthsync-lock-test/s.zarr")
    assert store.video_lock("v") is None and not store.video_in_use("v")
    with store.lock_video("v", timeout=0):
        with store.lock_video("v", timeout=0):  # no exclusion there (docs/operations.md, "Other object stores")
            pass


@pytest.mark.parametrize("code,text", [(28, "No space left on device"), (39, "Directory not empty")])
def test_store_failures_name_the_store_and_the_array(tmp_path, monkeypatch, code, text):
    from zarr.storage import LocalStore

    store, v = _video(tmp_path)

    async def fail(self, key, value, *a, **k):
        raise OSError(code, text, "0")

    monkeypatch.setattr(LocalStore, "set", fail)
    with pytest.raises(StoreError) as err:
        v.write_array("gt/depth", np.ones((2, 3, 3), np.float32), cache_key="k")
    msg = str(err.value)
    assert store.url in msg and repr(v.video_id) in msg and "'gt/depth'" in msg and f"[Errno {code}] {text}" in msg
    with pytest.raises(StoreError, match=r"'windows/x/w000'.*\[Errno %d\]" % code):
        v.write_group("windows/x/w000", {"values": np.ones((2, 3, 3), np.float32)}, cache_key="k")
    monkeypatch.undo()
    arr = v.create_array("normals/n", (2, 3, 4, 4), np.float32, cache_key="n")
    monkeypatch.setattr(LocalStore, "set", fail)
    with pytest.raises(StoreError, match=r"store .*, video .*: cannot write array 'normals/n'"):
        arr[0:1] = np.ones((1, 3, 4, 4), np.float32)
