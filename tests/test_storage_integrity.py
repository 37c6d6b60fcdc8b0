"""Completion records that prove their data (issue 40, findings 4 and 7): a record carries, for each of
its arrays, the shape, dtype, number of chunks and a checksum per chunk, computed from what was written;
``VideoGroup.verify`` checks them, a task's cache check recomputes a node that fails (one log line), and
``depthsync status --verify`` lists the failures. On local folders the data is fsynced before its record,
the record before its folder."""
from __future__ import annotations

import json
import logging
import os

import numpy as np
import pytest
from depthsync_storage import DepthStore, StoreError

DATA = np.arange(4 * 5 * 6, dtype=np.float32).reshape(4, 5, 6) + 1  # no chunk is all fill value


def _video(tmp_path):
    store = DepthStore.open(str(tmp_path / "s.zarr"))
    store.claim_video("clip.mp4", source="/data/clip.mp4")
    return store, store.video("clip")


def _chunk_files(store: DepthStore, path: str) -> list[str]:
    root = os.path.join(store.url, "clip", path, "c")
    return sorted(os.path.join(d, f) for d, _, files in os.walk(root) for f in files)


def _lookup(v, path, key):
    from depthsync_flows.tasks import cache

    return cache.lookup(v, "stitch", path, key)


@pytest.mark.parametrize("damage", ["deleted", "corrupt", "same-size"])
def test_a_damaged_chunk_fails_verification_and_the_task_recomputes(tmp_path, damage):
    store, v = _video(tmp_path)
    v.write_group("stitched/k", {"depth": DATA}, cache_key="k")
    assert v.verify("stitched/k") == [] and _lookup(v, "stitched/k", "k") is not None
    files = _chunk_files(store, "stitched/k/depth")
    assert len(files) == 4  # one chunk per frame
    victim = files[1]
    if damage == "deleted":  # reads as the fill value (zeros)
        os.remove(victim)
    elif damage == "corrupt":  # not zstd any more: reading raises
        with open(victim, "wb") as f:
            f.write(b"not a chunk")
    else:  # another frame's bytes in its place: decodes fine, to the wrong data
        with open(files[2], "rb") as src, open(victim, "wb") as dst:
            dst.write(src.read())
    problems = v.verify("stitched/k")
    assert problems and "depth" in problems[0] and "chunk 1" in problems[0], problems
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append  # Prefect's logging set-up may replace the root's handlers (caplog's)
    logger = logging.getLogger("depthsync.flows")
    logger.addHandler(handler)
    try:
        assert _lookup(v, "stitched/k", "k") is None  # the task computes it again
    finally:
        logger.removeHandler(handler)
    lines = [r.getMessage() for r in records if "fails verification" in r.getMessage()]
    assert len(lines) == 1 and "stitch k" in lines[0] and "stitched/k" in lines[0], lines
    v.write_group("stitched/k", {"depth": DATA}, cache_key="k")  # the recomputation repairs it
    assert v.verify("stitched/k") == [] and _lookup(v, "stitched/k", "k") is not None


def test_an_array_written_in_parts_and_a_single_array_carry_checksums(tmp_path):
    store, v = _video(tmp_path)
    v.create_group("windows/k/w000", cache_key="k")
    arr = v.create_array("windows/k/w000/values", (4, 5, 6), np.float32, cache_key="k")
    arr[0:3] = DATA[0:3].astype(np.float64)  # cast on write, as zarr does
    arr[3] = DATA[3]
    vis = v.create_array("windows/k/w000/visible", (7, 4), bool, cache_key="k")
    vis[:, 1:3] = True  # not along the chunks: read back at finish
    v.finish("windows/k/w000", "k")
    v.write_array("decoded/k/intrinsics", np.eye(3), cache_key="k")
    for path in ("windows/k/w000", "decoded/k/intrinsics"):
        rec = v.record(path)
        sums = rec["checksums"]
        assert all({"shape", "dtype", "chunks", "crc32"} <= set(s) for s in sums.values()), sums
        assert v.verify(path) == [], path
    assert v.record("windows/k/w000")["checksums"]["values"]["chunks"] == 4
    os.remove(_chunk_files(store, "windows/k/w000/values")[3])
    assert v.verify("windows/k/w000") and v.verify("decoded/k/intrinsics") == []


def test_a_record_from_before_checksums_is_trusted_and_said_unverifiable(tmp_path, capsys):
    store, v = _video(tmp_path)
    v.write_group("stitched/old", {"depth": DATA}, cache_key="old")
    v.write_group("stitched/new", {"depth": DATA}, cache_key="new")
    node = v.node("stitched/old")
    attrs = dict(node.attrs)
    attrs.pop("checksums")
    node.attrs.put(attrs)  # as an older version wrote it
    assert v.record("stitched/old") is not None and v.verify("stitched/old") is None
    assert _lookup(v, "stitched/old", "old") is not None
    from depthsync_flows import cli

    assert cli.main(["status", store.url, "--verify"]) == 0
    out = capsys.readouterr().out
    assert "unverifiable (written before checksums): stitched/old" in out and "FAILED" not in out, out
    os.remove(_chunk_files(store, "stitched/new/depth")[0])
    assert cli.main(["status", store.url, "--verify", "--video", "clip"]) == 1
    out = capsys.readouterr().out
    failed = [line for line in out.splitlines() if "FAILED" in line]
    assert len(failed) == 1 and "stitched/new" in failed[0] and "chunk 0" in failed[0], out
    assert cli.main(["status", store.url, "--verify", "--json"]) == 1
    (row,) = json.loads(capsys.readouterr().out)
    states = {r["path"]: r["state"] for r in row["verify"]}
    assert states["stitched/new"] == "failed" and states["stitched/old"] == "unverifiable", states


@pytest.mark.parametrize("how", ["parts", "whole"])
def test_stale_metadata_of_one_writer_never_completes_another_writers_data(tmp_path, monkeypatch, how):
    """Two writers of one array without a lock (an object store without leases): A checks that the array is
    still its own, then B replaces it and has written 3 of its 4 frames when A sets its record. The store
    must not end with a complete record over 3 frames: A's finish fails, or what reads as complete is
    whole."""
    from depthsync_storage.video import VideoGroup

    store, a = _video(tmp_path)
    b = store.video("clip")
    path = "stitched/k/depth"
    real = VideoGroup._same_writer
    raced = []

    def race(self, p, token):
        real(self, p, token)
        if self is a and not raced:  # B's writes land between A's check and A's record
            raced.append(p)
            arr = b.create_array(path, DATA.shape, np.float32, cache_key="k")
            arr[0:3] = DATA[0:3] * 2

    monkeypatch.setattr(VideoGroup, "_same_writer", race)
    try:
        if how == "parts":
            arr = a.create_array(path, DATA.shape, np.float32, cache_key="k")
            arr[0:4] = DATA
            a.finish(path, "k")
        else:
            a.write_array(path, DATA, cache_key="k")
    except StoreError as exc:
        assert "replaced by another writer" in str(exc)
    assert raced
    fresh = DepthStore.open(store.url, mode="r").video("clip")
    if fresh.record(path) is not None and fresh.verify(path) != []:
        pytest.fail(f"a complete record over data that fails verification: {fresh.verify(path)}")
    if fresh.record(path) is not None:
        got = fresh.read(path)
        assert (got == DATA).all() or (got == DATA * 2).all(), got[:, 0, 0]


@pytest.mark.parametrize("how", ["group", "parts"])
def test_on_a_folder_the_data_is_fsynced_then_the_record_then_its_folder(tmp_path, monkeypatch, how):
    """Finding 7: a power loss must not leave a record without its data. Every file of the node is fsynced
    while its record still says incomplete, then the record's zarr.json, then the node's folder and the
    folders above it. (The fallback, file by file, where there is no syncfs(2); the one-flush path:
    tests/test_storage_flush.py.)"""
    import depthsync_storage.flush as SV

    monkeypatch.setattr(SV, "SYNCFS", None)
    store, v = _video(tmp_path)
    node_dir = os.path.join(store.url, "clip", "stitched", "k")
    record_file = os.path.join(node_dir, "zarr.json")
    real = os.fsync
    calls: list[tuple[str, bool]] = []

    def fsync(fd):
        path = os.readlink(f"/proc/self/fd/{fd}")
        with open(record_file, encoding="utf-8") as f:
            complete = json.load(f).get("attributes", {}).get("complete") is True
        calls.append((path, complete))
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    if how == "group":
        v.write_group("stitched/k", {"depth": DATA}, cache_key="k")
    else:
        v.create_group("stitched/k", cache_key="k")
        arr = v.create_array("stitched/k/depth", DATA.shape, np.float32, cache_key="k")
        arr[0:2] = DATA[0:2]
        arr[2:4] = DATA[2:4]
        v.finish("stitched/k", "k")
    data_files = _chunk_files(store, "stitched/k/depth") + [os.path.join(node_dir, "depth", "zarr.json")]
    synced = [p for p, _ in calls]
    for f in data_files:
        assert f in synced, (f, calls)
        assert not calls[synced.index(f)][1], f"{f} was fsynced after the record was set"
    last_data = max(synced.index(f) for f in data_files)
    rec = max(i for i, (p, done) in enumerate(calls) if p == record_file and done)
    assert last_data < rec
    after = synced[rec + 1:]
    assert node_dir in after and os.path.dirname(node_dir) in after, after


def test_a_damaged_decode_is_decoded_again(tmp_path, scene_folder):
    """The decode task checks its arrays' checksums as the other tasks' cache check does: a deleted
    frame chunk is decoded again (one line), not answered as cached with a frame of zeros."""
    from conftest import small_settings

    from depthsync_flows import tasks

    s = small_settings(tmp_path / "d.zarr")
    store = DepthStore.open(s.store)
    vid = store.claim_video("room", str(scene_folder))
    first = tasks.decode_frames.fn(s.to_dict(), str(scene_folder), vid)
    v = store.video(vid)
    frames_path = f"{first['path']}/frames"
    want = v.read(frames_path)
    assert tasks.decode_frames.fn(s.to_dict(), str(scene_folder), vid)["cached"]
    root = os.path.join(store.url, vid, frames_path, "c")
    chunk = sorted(os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs)[3]
    os.remove(chunk)
    assert v.verify(frames_path)
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("depthsync.flows")
    logger.addHandler(handler)
    try:
        again = tasks.decode_frames.fn(s.to_dict(), str(scene_folder), vid)
    finally:
        logger.removeHandler(handler)
    assert not again["cached"] and again["key"] == first["key"]
    assert any("recomputing: decode" in r.getMessage() and "fails verification" in r.getMessage() for r in records)
    np.testing.assert_array_equal(v.read(frames_path), want)
    assert v.verify(frames_path) == []
