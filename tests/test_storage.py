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

    def die(node, key):
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(store_mod.VideoGroup, "_finish", staticmethod(die))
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
