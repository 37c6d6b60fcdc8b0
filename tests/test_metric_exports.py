"""``known-cameras``' depth in its cameras' units, end to end: the stitch records the anchoring's map
inverted, the evaluation reports the depth's errors unaligned and scale-only beside the affine fit,
``--anchors poses`` exports it (metric, no fit) and the Python API returns it; a result not anchored to
cameras is refused with one line."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SMALL, finished_baseline, small_settings
from depthsync_flows import cli, tasks
from depthsync_flows import export as E
from depthsync_flows.export_request import ExportError
from depthsync_flows.metric_units import pose_metric
from depthsync_storage import DepthStore, layout

from depthsync_tasks.evaluation.metric_depth import converted_depth


def _known_cameras(d):
    s = small_settings(d["store"], preset="known-cameras")
    # the test scene's 12-frame windows have little baseline: accept rays 0.5 degrees apart
    s.config = s.method().override({"post.anchor_min_parallax_deg": 0.5, "post.anchor_min_points": 4}).to_dict()
    wset = tasks.windows_key(s, d["frames"], d["windows"], d["tracks_set"], d["normals"])
    prev = None
    for i, w in enumerate(d["windows"]):
        prev = tasks.denoise.fn(s.to_dict(), d["video_id"], wset, i, w, SMALL["overlap"] if i else 0,
                                prev and prev["key"], d["tracks"][i], d["normals"], d["frames"])
    st = tasks.stitch.fn(s.to_dict(), d["video_id"], wset, [list(w) for w in d["windows"]], prev["key"], d["frames"])
    return s, st


@pytest.fixture(scope="module")
def anchored(decoded_store, tmp_path_factory):
    import shutil

    dst = tmp_path_factory.mktemp("metric") / "store.zarr"
    shutil.copytree(decoded_store["store"], dst)
    d = {**decoded_store, "store": str(dst), "settings": dict(decoded_store["settings"], store=str(dst))}
    s, st = _known_cameras(d)
    ev = tasks.evaluate.fn(s.to_dict(), d["video_id"], d["frames"], st, d["windows"], d["tracks"])
    return {**d, "s": s, "stitch": st, "eval": ev}


def test_the_stitch_records_the_depth_in_the_poses_units(anchored):
    v = DepthStore.open(anchored["store"]).video(anchored["video_id"])
    rec = v.read_attrs(anchored["stitch"]["path"])["metric"]
    assert rec["metric"] and rec["unit"] == "m" and rec["cameras"] == "input"
    assert "assumed" in rec["said"]  # the generic format's poses.txt states no units
    assert rec["anchored_windows"] >= 1 and rec["windows"] == len(anchored["windows"])
    # a result stitched before the record existed: made again from the windows' records, the same
    attrs = v.read_attrs(anchored["stitch"]["path"])
    del attrs["metric"]
    v.node(anchored["stitch"]["path"]).attrs.clear()
    v.node(anchored["stitch"]["path"]).attrs.update(attrs)
    try:
        again = pose_metric(v, anchored["stitch"]["path"])
        assert {k: again[k] for k in rec} == rec
    finally:
        v.node(anchored["stitch"]["path"]).attrs.update({"metric": rec})


def test_the_evaluation_reports_unaligned_and_scale_only_errors(anchored):
    m = anchored["eval"]["metrics"]["metric"]
    assert m["is_metric"] and set(m) >= {"unaligned", "scale_only", "affine", "units"}
    assert m["affine"]["abs_rel"] == anchored["eval"]["metrics"]["depth"]["abs_rel"]
    # the anchored depth is in metres (the test scene's poses are exact, the model is small): the best scale
    # per video is near 1, and depth in another unit (x10) would be ~9 off
    assert m["unaligned"]["abs_rel"] < 0.5 and 0.5 < m["scale_only"]["scale"] < 2.0
    assert m["valid_pixels"] > 0 and m["cameras"] == "input" and m["anchored_windows"] >= 1


def test_anchors_poses_exports_the_depth_in_metres_without_a_fit(anchored, tmp_path):
    rec = E.export(anchored["store"], ["npz"], str(tmp_path), anchored["video_id"],
                   stitched=anchored["stitch"]["path"], output_resolution="processing", anchors="poses")[0]
    z = np.load(rec["files"]["npz"])
    meta = json.loads(str(z["meta"]))
    v = DepthStore.open(anchored["store"]).video(anchored["video_id"])
    pm = pose_metric(v, anchored["stitch"]["path"])
    disp = v.read(f"{anchored['stitch']['path']}/disparity")
    far = meta["conversion"]["max_depth"]
    np.testing.assert_allclose(z["depth"], converted_depth(disp, pm["scale"], pm["shift"], "disparity", far),
                               rtol=1e-5)
    assert meta["values"] == "metric" and "no ground truth" in rec["meaning"]
    # the exported depth against the scene's true depth, as the evaluation measured it unaligned
    gt = v.read(f"{anchored['frames']['path']}/{layout.GT_DEPTH}")
    ok = gt > 0
    err = float(np.mean(np.abs(z["depth"][ok] - gt[ok]) / gt[ok]))
    assert err == pytest.approx(anchored["eval"]["metrics"]["metric"]["unaligned"]["abs_rel"], rel=1e-3)


def test_a_result_not_anchored_to_cameras_is_refused(decoded_store, tmp_path, capsys):
    s, st = finished_baseline(decoded_store, tmp_path / "store.zarr")
    with pytest.raises(ExportError, match="not anchored to cameras; expected a result of preset known-cameras"):
        E.export(str(tmp_path / "store.zarr"), ["npz"], str(tmp_path / "out"), decoded_store["video_id"],
                 stitched=st["path"], output_resolution="processing", anchors="poses")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    rc = cli.main(["run", decoded_store["source"], "--store", str(tmp_path / "s2.zarr"), "--preset", "baseline",
                   "--export", "npz", "--anchors", "poses"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--anchors poses: preset 'baseline' does not anchor" in err[0], err


def test_the_python_api_returns_the_metric_depth(anchored):
    from depthsync_flows import api

    v = DepthStore.open(anchored["store"]).video(anchored["video_id"])
    name = v.read_attrs("")["name"] if "name" in v.read_attrs("") else anchored["video_id"]
    r = api.open_result(anchored["store"], name, "known-cameras")
    assert r.metric_depth is not None and r.metric_depth.shape == r.depth.shape and "metres" in r.units
