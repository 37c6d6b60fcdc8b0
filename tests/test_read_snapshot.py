"""Reading a finished video cheaply (issue 41, part 3): within a read snapshot
(``depthsync_storage.snapshot``, which the probe mode of the tasks enters) a node, its completion record
and its checksum pass are read from the store once however many lookups ask for them; a write forgets
what was read; and the checksum pass reads whole rows of chunks in one call yet still names the one
chunk that is damaged."""
from __future__ import annotations

import os

import numpy as np
import pytest
from depthsync_storage import DepthStore
from depthsync_storage import video as video_module
from depthsync_storage.snapshot import read_snapshot

DATA = np.arange(6 * 5 * 4, dtype=np.float32).reshape(6, 5, 4) + 1  # one chunk per frame, none all fill value


def _video(tmp_path):
    store = DepthStore.open(str(tmp_path / "s.zarr"))
    store.claim_video("clip.mp4", source="/data/clip.mp4")
    return store, store.video("clip")


def _count_reads(monkeypatch) -> dict[str, int]:
    """How often the store's metadata is read for a node, and how often array values are fetched."""
    counts = {"nodes": 0, "values": 0}
    fresh, slab = video_module.VideoGroup._fresh_node, video_module._read_slab

    def counted_node(self, path):
        counts["nodes"] += 1
        return fresh(self, path)

    def counted_slab(*a, **k):
        counts["values"] += 1
        return slab(*a, **k)

    monkeypatch.setattr(video_module.VideoGroup, "_fresh_node", counted_node)
    monkeypatch.setattr(video_module, "_read_slab", counted_slab)
    return counts


def test_a_snapshot_reads_each_node_and_its_data_once(tmp_path, monkeypatch):
    store, v = _video(tmp_path)
    v.write_group("stitched/k", {"depth": DATA, "disparity": DATA * 2}, cache_key="k")
    counts = _count_reads(monkeypatch)
    for _ in range(3):  # outside a snapshot: every lookup reads the store again
        assert v.record("stitched/k")["cache_key"] == "k" and v.verify("stitched/k") == []
    outside = dict(counts)
    assert outside["values"] == 3 * 2  # both arrays, each lookup
    counts.update(nodes=0, values=0)
    with read_snapshot():
        for _ in range(3):
            other = store.video("clip")  # another handle on the same video, as each task opens its own
            assert other.record("stitched/k")["cache_key"] == "k" and other.verify("stitched/k") == []
    assert counts["values"] == 2  # each array's values once
    assert counts["nodes"] == 3 < outside["nodes"] / 3  # the group and its two arrays, once each


def test_a_record_read_in_a_snapshot_is_the_callers_own_copy(tmp_path):
    _, v = _video(tmp_path)
    v.write_group("stitched/k", {"depth": DATA}, cache_key="k", attrs={"note": {"a": 1}})
    with read_snapshot():
        rec = v.record("stitched/k")
        rec["note"]["a"] = 2
        rec["cache_key"] = "changed"
        again = v.record("stitched/k")
    assert again["cache_key"] == "k" and again["note"] == {"a": 1}


def test_a_write_in_a_snapshot_forgets_what_was_read(tmp_path):
    _, v = _video(tmp_path)
    v.write_group("stitched/k", {"depth": DATA}, cache_key="k")
    with read_snapshot():
        assert v.record("stitched/k")["cache_key"] == "k" and v.record("stitched/j") is None
        v.write_group("stitched/j", {"depth": DATA + 1}, cache_key="j")
        v.invalidate("stitched/k")
        assert v.record("stitched/j")["cache_key"] == "j"
        assert v.record("stitched/k") is None
        assert v.verify("stitched/k") == ["stitched/k: no complete record"]


@pytest.mark.parametrize("slab_bytes", [1, 3 * 5 * 4 * 4, 1 << 30])  # a chunk, three chunks, the whole array
def test_the_checksum_pass_in_slabs_names_the_damaged_chunk(tmp_path, monkeypatch, slab_bytes):
    monkeypatch.setattr(video_module, "SLAB_BYTES", slab_bytes)
    store, v = _video(tmp_path)
    v.write_group("stitched/k", {"depth": DATA}, cache_key="k")
    assert v.verify("stitched/k") == []
    root = os.path.join(store.url, "clip", "stitched/k/depth", "c")
    files = sorted(os.path.join(d, f) for d, _, names in os.walk(root) for f in names)
    assert len(files) == 6
    with open(files[4], "wb") as f:  # not zstd any more: the slab that holds it cannot be read whole
        f.write(b"not a chunk")
    with open(files[1], "rb") as src, open(files[2], "wb") as dst:  # decodes fine, to another frame's values
        dst.write(src.read())
    problems = v.verify("stitched/k")
    assert len(problems) == 2, problems
    assert "chunk 2 " in problems[0] and "does not match its checksum" in problems[0]
    assert "chunk 4 " in problems[1] and "unreadable" in problems[1]


def test_the_probe_of_a_finished_video_reads_in_a_snapshot(tmp_path):
    from depthsync_flows.tasks import cache
    from depthsync_storage import snapshot

    assert not snapshot.active()
    with cache.probe():
        assert snapshot.active()
    assert not snapshot.active()
