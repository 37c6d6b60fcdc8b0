"""One flush per node on a local folder (issue 41): ``VideoGroup._finish`` brings a node's data to the disk
with one ``syncfs(2)`` of its filesystem while the record still says incomplete, then writes the record and
fsyncs it, then the folders that name it; where there is no syncfs, or it fails, every file and folder is
fsynced as before (that order: tests/test_storage_integrity.py)."""
from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest
from depthsync_storage import DepthStore

import depthsync_storage.flush as SV

DATA = np.arange(6 * 5 * 6, dtype=np.float32).reshape(6, 5, 6) + 1  # no chunk is all fill value


def _video(tmp_path):
    store = DepthStore.open(str(tmp_path / "s.zarr"))
    store.claim_video("clip.mp4", source="/data/clip.mp4")
    return store, store.video("clip")


def _chunk_files(node_dir: str) -> list[str]:
    return sorted(os.path.join(d, f) for d, _, files in os.walk(node_dir) for f in files
                  if os.path.join(d, f) != os.path.join(node_dir, "zarr.json"))


def _complete(record_file: str) -> bool:
    with open(record_file, encoding="utf-8") as f:
        return json.load(f).get("attributes", {}).get("complete") is True


class _Calls:
    """Records every syncfs and fsync as (kind, path of the fd, whether the node's record said complete, the
    node's files then), passing each on to the real call (or answering ``syncfs_rc`` without calling)."""

    def __init__(self, monkeypatch, node_dir: str, syncfs_rc: int | None = None):
        self.node_dir, self.record = node_dir, os.path.join(node_dir, "zarr.json")
        self.calls: list[tuple[str, str, bool, list[str]]] = []
        real_fsync, real_syncfs = os.fsync, SV.SYNCFS

        def note(kind: str, fd: int) -> None:
            path = os.readlink(f"/proc/self/fd/{fd}")
            files = _chunk_files(self.node_dir) if os.path.isdir(self.node_dir) else []
            self.calls.append((kind, path, _complete(self.record), files))

        def fsync(fd):
            note("fsync", fd)
            return real_fsync(fd)

        def syncfs(fd):
            note("syncfs", fd)
            return real_syncfs(fd) if syncfs_rc is None else syncfs_rc

        monkeypatch.setattr(os, "fsync", fsync)
        monkeypatch.setattr(SV, "SYNCFS", syncfs)

    def of(self, kind: str) -> list[tuple[str, str, bool, list[str]]]:
        return [c for c in self.calls if c[0] == kind]


linux_only = pytest.mark.skipif(SV.SYNCFS is None, reason="this system's libc has no syncfs(2) (Linux only)")


@linux_only
@pytest.mark.parametrize("how", ["group", "parts", "array"])
def test_one_syncfs_while_the_record_says_incomplete_then_the_record_then_its_folders(tmp_path, monkeypatch, how):
    store, v = _video(tmp_path)
    node_dir = os.path.join(store.url, "clip", "stitched", "k")
    calls = _Calls(monkeypatch, node_dir)
    if how == "group":
        v.write_group("stitched/k", {"depth": DATA, "conf": DATA * 2}, cache_key="k")
    elif how == "array":
        v.write_array("stitched/k", DATA, cache_key="k")
    else:
        v.create_group("stitched/k", cache_key="k")
        arr = v.create_array("stitched/k/depth", DATA.shape, np.float32, cache_key="k")
        for t in range(len(DATA)):
            arr[t:t + 1] = DATA[t:t + 1]
        v.finish("stitched/k", "k")
    (kind, path, complete, files_then), = calls.of("syncfs")  # one, whatever the number of chunk files
    assert path == node_dir and not complete
    assert files_then == _chunk_files(node_dir) and len(files_then) >= len(DATA)  # every chunk written by then
    synced = [c[1] for c in calls.of("fsync")]
    assert not set(synced) & set(files_then), "a chunk file was fsynced on its own as well"
    first = calls.calls.index(calls.of("syncfs")[0])
    after = [(c[1], c[2]) for c in calls.calls[first + 1:]]
    assert after[0] == (calls.record, True), after  # the record next, once it says complete
    assert node_dir in [p for p, _ in after[1:]] and os.path.dirname(node_dir) in [p for p, _ in after[1:]], after
    got = DepthStore.open(store.url, mode="r").video("clip")
    assert got.verify("stitched/k") == []


@linux_only
def test_a_failing_syncfs_falls_back_to_each_file(tmp_path, monkeypatch):
    store, v = _video(tmp_path)
    node_dir = os.path.join(store.url, "clip", "stitched", "k")
    calls = _Calls(monkeypatch, node_dir, syncfs_rc=-1)
    v.write_group("stitched/k", {"depth": DATA}, cache_key="k")
    assert len(calls.of("syncfs")) == 1
    data = _chunk_files(node_dir)
    synced = {c[1]: c[2] for c in calls.of("fsync")}
    for f in data:
        assert f in synced and synced[f] is False, (f, calls.calls)
    assert os.path.join(node_dir, "depth") in synced and synced[calls.record] is True


def test_without_syncfs_each_file_is_fsynced(tmp_path, monkeypatch):
    store, v = _video(tmp_path)
    node_dir = os.path.join(store.url, "clip", "stitched", "k")
    monkeypatch.setattr(SV, "SYNCFS", None)
    seen: list[int] = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (seen.append(fd), real(fd))[1])
    v.write_group("stitched/k", {"depth": DATA}, cache_key="k")
    assert len(seen) > len(_chunk_files(node_dir))  # each chunk, each folder, the record, the folders above


def test_syncfs_is_looked_up_on_linux_only(monkeypatch):
    monkeypatch.setattr(sys, "platform", "darwin")
    assert SV.libc_syncfs() is None
    monkeypatch.setattr(sys, "platform", "linux")
    fn = SV.libc_syncfs()
    if os.uname().sysname == "Linux":
        assert fn is not None
        fd = os.open(os.getcwd(), os.O_RDONLY)
        try:
            assert fn(fd) == 0
        finally:
            os.close(fd)


def test_a_folder_that_cannot_be_opened_is_no_flush(tmp_path, monkeypatch):
    monkeypatch.setattr(SV, "SYNCFS", lambda fd: 0)
    monkeypatch.setattr(SV, "fs_kind", lambda folder: "ext4")
    assert SV.syncfs(str(tmp_path / "absent")) is False
    assert SV.syncfs(str(tmp_path)) is True


def test_a_filesystem_not_known_to_sync_whole_is_fsynced_file_by_file(tmp_path, monkeypatch):
    """A FUSE or network mount's syncfs may return before the data is where fsync puts it: file by file there."""
    store, v = _video(tmp_path)
    node_dir = os.path.join(store.url, "clip", "stitched", "k")
    calls = _Calls(monkeypatch, node_dir)
    monkeypatch.setattr(SV, "fs_kind", lambda folder: "fuse.sshfs")
    v.write_group("stitched/k", {"depth": DATA}, cache_key="k")
    assert calls.of("syncfs") == []
    synced = {c[1]: c[2] for c in calls.of("fsync")}
    assert all(f in synced and synced[f] is False for f in _chunk_files(node_dir)), calls.calls


@linux_only
def test_the_filesystem_kind_is_read_from_mountinfo(tmp_path):
    kind = SV.fs_kind(str(tmp_path))
    assert isinstance(kind, str) and kind, kind  # this machine's tmp folder: a mount in /proc/self/mountinfo
    assert SV.fs_kind("/proc") == "proc" and "proc" not in SV.SYNCFS_FILESYSTEMS
    assert SV.fs_kind(str(tmp_path / "absent")) is None
