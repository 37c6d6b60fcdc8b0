"""Decoded inputs keyed like every other result (issue 11, part 2): decodes at two resolutions sit
side by side in one store, neither invalidates the other, switching model, tracker or preset at one
resolution never re-decodes, and every result records (and requires) the decode it was made from.
"""
from __future__ import annotations

from pathlib import Path

from conftest import small_settings
from depthsync_flows.video import run_video
from depthsync_storage import DepthStore, layout


def _run(scene_folder, store, hw, **changes):
    s = small_settings(store, preset=changes.pop("preset", "baseline"), resolution=list(hw), **changes)
    return run_video(str(scene_folder), s.to_dict(), plain=True)


def _results(v):
    """Every complete result of the video: (path, record) for tracks and windows (per window),
    normals, stitched, metrics."""
    out = []
    for group in (layout.TRACKS, layout.WINDOWS):
        for k in v.children(group):
            for w in v.children(f"{group}/{k}"):
                out.append(f"{group}/{k}/{w}")
    for group in (layout.NORMALS, layout.STITCHED, layout.METRICS):
        out += [f"{group}/{k}" for k in v.children(group)]
    return [(p, v.record(p)) for p in out]


def test_two_resolutions_coexist_and_a_third_run_computes_nothing(scene_folder, tmp_path):
    store = tmp_path / "res.zarr"
    a = _run(scene_folder, store, (64, 64))
    b = _run(scene_folder, store, (96, 128))
    c = _run(scene_folder, store, (64, 64))
    assert "decode" in a["computed"] and "decode" in b["computed"]
    assert c["computed"] == [], c["computed"]
    assert c["stitched"] == a["stitched"] != b["stitched"]
    assert a["resolution"] == [64, 64] and b["resolution"] == [96, 128]

    v = DepthStore.open(store, mode="r").video(a["video"])
    decodes = v.children(layout.DECODED)
    assert len(decodes) == 2
    shapes = {}
    for dk in decodes:
        rec = v.record(f"{layout.DECODED}/{dk}/{layout.FRAMES}")
        assert rec is not None and rec["cache_key"] == dk
        shapes[dk] = tuple(rec["shape"])  # [T,H,W,3]
        assert v.shape(f"{layout.DECODED}/{dk}/{layout.GT_DEPTH}") == shapes[dk][:3]
    assert sorted(s[1:3] for s in shapes.values()) == [(64, 64), (96, 128)]
    # every stored result names the decode it was made from, which is there, and matches its frames; windows and
    # tracks keyed on the frames' digests (issue 41: tasks.incremental, "content" in their record) name it without
    # requiring it, since their keys stay valid for every later decode of the same frames (a grown input)
    results = _results(v)
    assert len(results) > 10
    for path, rec in results:
        assert rec is not None, path
        need = [p for p in (rec.get("requires") or {}) if p.startswith(f"{layout.DECODED}/")]
        if rec.get("content"):
            assert path.startswith((layout.WINDOWS, layout.TRACKS)) and not need, (path, rec.get("requires"))
            need = [f"{rec['decode']}/{layout.FRAMES}"]
        assert len(need) == 1, (path, rec.get("requires"))
        dk = need[0].split("/")[1]
        T, H, W = shapes[dk][:3]
        if path.startswith(layout.WINDOWS):
            assert v.shape(f"{path}/values")[1:] == (H, W), path
        if path.startswith(layout.TRACKS):
            pts = v.read(f"{path}/points")
            assert pts.shape[1] == rec["end"] - rec["start"]
            assert (pts[..., 0] <= W).all() and (pts[..., 1] <= H).all(), path
        if path.startswith(layout.STITCHED):
            assert v.shape(f"{path}/depth") == (T, H, W) and rec["decode"] == f"{layout.DECODED}/{dk}"


def test_switching_model_tracker_or_preset_never_re_decodes(scene_folder, tmp_path):
    store = tmp_path / "switch.zarr"
    first = _run(scene_folder, store, (64, 64))
    assert "decode" in first["computed"]
    for changes in ({"tracker": {"kind": "tracker", "name": "dis", "options": {}}}, {"preset": "lite"},
                    {"model": {"kind": "model", "name": "depthsync-small", "options": {}}}):
        r = _run(scene_folder, store, (64, 64), **changes)
        assert "decode" in r["cached"] and "decode" not in r["computed"], (changes, r["computed"])
    v = DepthStore.open(store, mode="r").video(first["video"])
    assert len(v.children(layout.DECODED)) == 1
    # three requests (toy-svd, then depthsync-small: the same resolution) point at the one decode
    reqs = {v.record(f"{layout.DECODE_REQUESTS}/{k}")["decode"] for k in v.children(layout.DECODE_REQUESTS)}
    assert reqs == set(v.children(layout.DECODED)) and len(v.children(layout.DECODE_REQUESTS)) == 2


def test_a_result_is_answered_only_while_its_decode_is_there(scene_folder, tmp_path):
    store = tmp_path / "gone.zarr"
    first = _run(scene_folder, store, (64, 64))
    v = DepthStore.open(store).video(first["video"])
    (dk,) = v.children(layout.DECODED)
    tracks = [p for p, _ in _results(v) if p.startswith(layout.TRACKS)]
    assert tracks and all(v.record(p) is not None for p in tracks)
    frames_meta = Path(store, first["video"], layout.DECODED, dk, layout.FRAMES, "zarr.json")
    frames_meta.unlink()  # the decode is gone: nothing made from it counts as complete, but for the windows and
    # tracks keyed on the frames' digests (issue 41), which require no decode: their keys name the frames themselves
    results = _results(v)
    assert all(rec is None for p, rec in results if not p.startswith((layout.WINDOWS, layout.TRACKS)))
    assert all(rec is not None and rec.get("content") for p, rec in results
               if p.startswith((layout.WINDOWS, layout.TRACKS)))
    again = _run(scene_folder, store, (64, 64))
    # decoding again gives the same content and so the same keys: only the decode is computed
    assert again["computed"] == ["decode"], again["computed"]
    assert again["stitched"] == first["stitched"]
    assert all(rec is not None for _, rec in _results(v))
    assert v.shape(f"{layout.DECODED}/{dk}/{layout.FRAMES}") == (24, 64, 64, 3)
