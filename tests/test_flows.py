"""Tasks (through ``task.fn()`` on the session's decoded store) and the video flow (through the
session's Prefect harness): cache keys, completion records, what is recomputed when."""
from __future__ import annotations

import numpy as np
import pytest
import zarr
from conftest import SMALL, small_settings
from depthsync_flows import tasks
from depthsync_flows.resolution import resolve_resolution
from depthsync_flows.settings import RunSettings
from depthsync_storage import DepthStore, layout


# ---------------------------------------------------------------------- pure helpers
def test_resolve_resolution_rounds_to_the_model_multiple():
    assert resolve_resolution([70, 90], (480, 640), (64, 64), 16) == (64, 96)
    assert resolve_resolution([None, 128], (480, 640), (64, 64), 16) == (96, 128)
    assert resolve_resolution(None, (480, 640), (56, 72), 16) == (64, 80)
    assert resolve_resolution([3, 3], (480, 640), (64, 64), 16) == (16, 16)


def test_default_resolution_keeps_a_wide_inputs_aspect_ratio():
    """With no request, an input wider than the model's default aspect ratio (by more than the training
    crops' jitter) keeps its aspect ratio at the default height; 4:3, slightly wider and portrait inputs
    take the default."""
    small = ((96, 128), 16)
    assert resolve_resolution(None, (480, 640), *small) == (96, 128)  # 4:3: the default
    assert resolve_resolution(None, (180, 320), *small) == (96, 176)  # 16:9: 96 x 170.7, rounded
    assert resolve_resolution(None, (1080, 1920), *small) == (96, 176)
    assert resolve_resolution(None, (400, 640), *small) == (96, 160)  # 16:10
    assert resolve_resolution(None, (480, 700), *small) == (96, 128)  # 1.094 x 4:3: within the factor
    assert resolve_resolution(None, (640, 360), *small) == (96, 128)  # portrait: the default (measured)
    assert resolve_resolution(None, None, *small) == (96, 128)  # size unknown
    assert resolve_resolution([None, 128], (180, 320), *small) == (80, 128)  # a request wins
    assert resolve_resolution([96, 128], (180, 320), *small) == (96, 128)
    with pytest.raises(ValueError, match="input's size"):
        resolve_resolution([None, 128], None, *small)


def test_decode_of_a_wide_input_keeps_its_aspect_ratio(tmp_path):
    """The decode task at the model's default resolution: a 3:1 input decodes at the default height
    and three times its width, a portrait one at the default."""
    from depthsync_tasks.inputs.synthetic import render_scene

    for name, (h, w), want in (("wide", (32, 96), (64, 192)), ("tall", (96, 32), (64, 64))):
        render_scene(seed=2, num_frames=3, height=h, width=w).write_folder(tmp_path / name)
        s = small_settings(tmp_path / "store.zarr", resolution=None)
        vid = DepthStore.open(s.store).claim_video(name, str(tmp_path / name))
        ref = tasks.decode_frames.fn(s.to_dict(), str(tmp_path / name), vid)
        assert (ref["height"], ref["width"]) == want, name


def test_rgb_float_layout():
    frames = np.zeros((2, 4, 5, 3), np.uint8)
    frames[..., 1] = 255
    rgb = tasks.rgb_float(frames)
    assert tuple(rgb.shape) == (2, 3, 4, 5) and float(rgb[:, 1].min()) == 1.0 and float(rgb[:, 0].max()) == 0.0


# ---------------------------------------------------------------------- cache keys
def _keys(s: RunSettings, d):
    frames = d["frames"]
    windows = d["windows"]
    normals = {"key": tasks.normals_key(s, frames)}
    tr = tasks.tracks_key(s, frames, windows)
    return {
        "decode": tasks.decode_request_key(s, d["source"]),
        "normals": normals["key"],
        "tracks": tr,
        "windows": tasks.windows_key(s, frames, windows, tr, normals),
    }


def test_swapping_the_tracker_changes_tracks_and_windows_keys_only(decoded_store):
    d = decoded_store
    base = _keys(RunSettings.from_dict(d["settings"]), d)
    swapped = RunSettings.from_dict(d["settings"])
    swapped.tracker = {"kind": "tracker", "name": "dis", "options": {}}
    other = _keys(swapped, d)
    assert other["decode"] == base["decode"] and other["normals"] == base["normals"]
    assert other["tracks"] != base["tracks"] and other["windows"] != base["windows"]


def test_changing_the_preset_changes_windows_keys_only(decoded_store):
    d = decoded_store
    base = _keys(RunSettings.from_dict(d["settings"]), d)
    for preset in ("baseline", "lite", "post-scale"):
        s = small_settings(d["store"], preset=preset)
        other = _keys(s, d)
        assert ({k: other[k] for k in ("decode", "normals", "tracks")}
                == {k: base[k] for k in ("decode", "normals", "tracks")})
        assert other["windows"] != base["windows"], preset


def test_plugin_version_is_part_of_the_key(decoded_store, monkeypatch):
    d = decoded_store
    s = RunSettings.from_dict(d["settings"])
    before = tasks.tracks_key(s, d["frames"], d["windows"])
    from depthsync_flows import components

    entry = components.registry().get("tracker", "lk")
    monkeypatch.setattr(type(entry), "version", property(lambda self: "999"))
    assert tasks.tracks_key(s, d["frames"], d["windows"]) != before


def test_window_key_chains_the_previous_window():
    a = tasks.window_key("W", 1, (8, 20), "k0")
    assert a != tasks.window_key("W", 1, (8, 20), "k0-other")
    assert a == tasks.window_key("W", 1, (8, 20), "k0")


# ---------------------------------------------------------------------- tasks on the cached store
def test_decoded_store_layout(decoded_store):
    d = decoded_store
    v = DepthStore.open(d["store"]).video(d["video_id"])
    f = d["frames"]
    assert (f["frames"], f["height"], f["width"]) == (SMALL["frames"], SMALL["height"], SMALL["width"])
    assert f["has_gt"] and f["has_gt_poses"]
    base = f["path"]
    assert base == f"decoded/{f['key']}" and v.children("decoded") == [f["key"]]
    assert v.shape(f"{base}/frames") == (SMALL["frames"], SMALL["height"], SMALL["width"], 3)
    assert v.shape(f"{base}/gt/depth") == (SMALL["frames"], SMALL["height"], SMALL["width"])
    assert v.shape(f"{base}/gt/poses") == (SMALL["frames"], 4, 4)
    assert v.read_attrs(f"{base}/gt/depth")["units"] == "metres"
    K = v.read(f"{base}/intrinsics")
    assert K.shape == (3, 3) and K[2, 2] == 1.0
    assert v.record(f"{base}/frames")["input_hash"] == f["input_hash"]
    # normal estimator 'none': a record that says so
    assert d["normals"]["available"] is False and v.record(d["normals"]["path"])["available"] is False
    # tracks: one group per window with points [N,T,2] and visible [N,T]
    for (start, end), ref in zip(d["windows"], d["tracks"]):
        pts = v.read(f"{ref['path']}/points")
        vis = v.read(f"{ref['path']}/visible")
        assert pts.shape[1:] == (end - start, 2) and vis.shape == pts.shape[:2] and vis.dtype == bool
        assert v.read_attrs(ref["path"])["plugins"]["tracker"]["name"] == "lk"


def test_tasks_return_cached_references(decoded_store, caplog):
    d = decoded_store
    caplog.set_level("INFO", logger="depthsync.flows")
    again = tasks.decode_frames.fn(d["settings"], d["source"], d["video_id"])
    assert again["cached"] and again["key"] == d["frames"]["key"]
    ref = tasks.track_window.fn(d["settings"], d["video_id"], d["tracks_set"], 0, d["windows"][0], d["frames"])
    assert ref["cached"] and ref["key"] == d["tracks"][0]["key"]
    assert f"cached: decode {d['frames']['key']}" in caplog.text
    assert f"cached: tracks {d['tracks'][0]['key']}" in caplog.text


def test_window_tasks_in_order_and_stitch(store_copy):
    """Two windows and the stitch of a 2-window plan on a copy of the cached store."""
    d = store_copy
    s = RunSettings.from_dict(d["settings"])
    windows = d["windows"][:2]
    wset = tasks.windows_key(s, d["frames"], windows, d["tracks_set"], d["normals"])
    r0 = tasks.denoise.fn(d["settings"], d["video_id"], wset, 0, windows[0], 0, None, d["tracks"][0], d["normals"],
                         d["frames"])
    assert not r0["cached"]
    # window 1 refuses to run after a window 0 that is not there under that key
    with pytest.raises(RuntimeError, match="needs window 0"):
        tasks.denoise.fn(d["settings"], d["video_id"], wset, 1, windows[1], SMALL["overlap"], "wrong-key",
                         d["tracks"][1], d["normals"], d["frames"])
    r1 = tasks.denoise.fn(d["settings"], d["video_id"], wset, 1, windows[1], SMALL["overlap"], r0["key"],
                          d["tracks"][1], d["normals"], d["frames"])
    v = DepthStore.open(d["store"]).video(d["video_id"])
    rec = v.record(r1["path"])
    assert rec["prev_key"] == r0["key"] and rec["cache_key"] == r1["key"]
    for part in ("denoiser", "vae", "scale_guidance", "geometry_guidance", "total"):
        assert part in rec["timing"]
    T = windows[1][1] - windows[1][0]
    assert v.shape(f"{r1['path']}/values") == (T, SMALL["height"], SMALL["width"])
    assert v.shape(f"{r1['path']}/latents")[0] == T
    assert rec["config_hash"] == s.method().window_hash() and "config_json" in rec
    assert rec["plugins"]["model"]["name"] == "toy-svd" and rec["plugins"]["model"]["version"]
    # cached on the second call
    assert tasks.denoise.fn(d["settings"], d["video_id"], wset, 1, windows[1], SMALL["overlap"], r0["key"],
                            d["tracks"][1], d["normals"], d["frames"])["cached"]
    st = tasks.stitch.fn(d["settings"], d["video_id"], wset, [list(w) for w in windows], r1["key"], d["frames"])
    srec = v.record(st["path"])
    assert srec["space"] == "disparity" and srec["conversion"]["shift"] == s.method().geometry.disparity_shift
    disp = v.read(f"{st['path']}/disparity")
    depth = v.read(f"{st['path']}/depth")
    assert disp.shape == (windows[1][1], SMALL["height"], SMALL["width"])
    from depthsync_tasks.geometry.alignment import depth_from_disparity

    g = s.method().geometry
    np.testing.assert_allclose(depth, depth_from_disparity(disp, g.disparity_shift, g.min_disparity), rtol=1e-6)


# ---------------------------------------------------------------------- the flow
def test_video_flow_end_to_end(flow_run):
    r = flow_run["result"]
    assert r["status"] == "completed" and r["windows"] == 3 and r["frames"] == SMALL["frames"]
    assert r["cached"] == [] and r["computed"][0] == "decode" and r["computed"].count("window") == 3
    m = r["metrics"]
    assert 0 < m["depth.abs_rel"] < 10 and 0 <= m["depth.delta1"] <= 1
    assert "depth.per_window.abs_rel" in m and "video.mfc.mfc" in m and "video.ate.ate" in m
    g = zarr.open_group(flow_run["store"], mode="r")
    st = g[f"{r['video']}/{r['stitched']}"]
    assert st.attrs["complete"] is True and st["depth"].shape == (SMALL["frames"], SMALL["height"], SMALL["width"])
    assert st["depth"].metadata.dimension_names == ("frame", "y", "x")
    assert st.attrs["plugins"]["model"]["name"] == "toy-svd"
    rec = dict(st.attrs)
    assert rec["run_settings"]["resolution"] == [SMALL["height"], SMALL["width"]]
    assert '"window"' in rec["config_json"] and rec["conversion"]["function"].endswith("depth_from_disparity")
    # the store opens in xarray without this package's help
    xr = pytest.importorskip("xarray")
    ds = xr.open_zarr(flow_run["store"], group=f"{r['video']}/{r['stitched']}", consolidated=False)
    assert ds["depth"].dims == ("frame", "y", "x") and ds.attrs["space"] == "disparity"
    np.testing.assert_array_equal(ds["depth"].values, st["depth"][...])
    vds = xr.open_zarr(flow_run["store"], group=f"{r['video']}/{rec['decode']}", consolidated=False)
    assert vds["frames"].shape == (SMALL["frames"], SMALL["height"], SMALL["width"], 3)
    mkey = [k for k in g[f"{r['video']}/metrics"].group_keys()][0]
    assert g[f"{r['video']}/metrics/{mkey}"].attrs["summary"]["depth.abs_rel"] == m["depth.abs_rel"]


def test_video_flow_second_run_recomputes_nothing(flow_run):
    from depthsync_flows.video import video_flow

    again = video_flow(flow_run["source"], flow_run["settings"], name="room")
    assert again["computed"] == []
    assert set(again["cached"]) == {"decode", "normals", "tracks", "window", "stitch", "evaluate"}
    assert again["stitched"] == flow_run["result"]["stitched"]


def test_video_flow_tracker_swap_recomputes_tracks_and_downstream(flow_run):
    from depthsync_flows.video import video_flow

    s = RunSettings.from_dict(flow_run["settings"])
    s.tracker = {"kind": "tracker", "name": "dis", "options": {}}
    r = video_flow(flow_run["source"], s.to_dict(), name="room-dis")
    assert set(r["cached"]) == {"decode", "normals"}
    assert set(r["computed"]) == {"tracks", "window", "stitch", "evaluate"}
    # both results sit side by side in the store
    v = DepthStore.open(flow_run["store"]).video(r["video"])
    assert len(v.children(layout.STITCHED)) == 2 and len(v.children(layout.TRACKS)) == 2


def test_video_flow_track_resolution_reaches_the_tracks_task(flow_run):
    """``track_resolution`` through the flow: the tracks (and what reads them) are recomputed from the
    input read at that size, decode and normals are kept, the points are in processing pixels."""
    from depthsync_flows.video import video_flow

    s = RunSettings.from_dict(flow_run["settings"])
    s.track_resolution = [128, 128]
    r = video_flow(flow_run["source"], s.to_dict(), name="room-track-128")
    assert set(r["cached"]) == {"decode", "normals"}
    assert set(r["computed"]) == {"tracks", "window", "stitch", "evaluate"}
    v = DepthStore.open(flow_run["store"]).video(r["video"])
    sets = [c for c in v.children(layout.TRACKS)
            if v.read_attrs(f"{layout.TRACKS}/{c}/w000").get("track_resolution") == [128, 128]]
    assert len(sets) == 1
    pts = v.read(f"{layout.TRACKS}/{sets[0]}/w000/points")
    assert pts.max() <= 63.5 and pts.min() >= -0.5


def test_tasks_on_an_fsspec_store(scene_folder):
    """The same tasks against a ``memory://`` store (any fsspec URL works the same way)."""
    s = small_settings("unused")
    s.store = "memory://depthsync-flows-test/store.zarr"
    settings = s.to_dict()
    vid = DepthStore.open(s.store).claim_video("room", str(scene_folder))
    frames = tasks.decode_frames.fn(settings, str(scene_folder), vid)
    assert not frames["cached"] and tasks.decode_frames.fn(settings, str(scene_folder), vid)["cached"]
    normals = tasks.estimate_normals.fn(settings, vid, frames)
    assert DepthStore.open(s.store, mode="r").video(vid).is_complete(normals["path"], normals["key"])


def test_dask_runner_names():
    from depthsync_flows.collection import make_task_runner
    from prefect_dask import DaskTaskRunner

    assert isinstance(make_task_runner("dask"), DaskTaskRunner)
    remote = make_task_runner("dask://10.0.0.5:8786")
    assert remote.address == "tcp://10.0.0.5:8786"
    with pytest.raises(ValueError, match="expected 'local', 'dask'"):
        make_task_runner("spark")


def test_video_flow_preset_change_recomputes_windows_only(flow_run):
    from depthsync_flows.video import video_flow

    s = small_settings(flow_run["store"], preset="lite")
    r = video_flow(flow_run["source"], s.to_dict(), name="room-lite")
    assert set(r["cached"]) == {"decode", "normals", "tracks"}
    assert set(r["computed"]) == {"window", "stitch", "evaluate"}


def _first_two_windows(d, s: RunSettings, wset: str):
    """Windows 0 and 1 of the decoded store ``d`` under settings ``s`` (task functions, no flow)."""
    w = d["windows"]
    r0 = tasks.denoise.fn(s.to_dict(), d["video_id"], wset, 0, w[0], 0, None, d["tracks"][0], d["normals"], d["frames"])
    r1 = tasks.denoise.fn(s.to_dict(), d["video_id"], wset, 1, w[1], SMALL["overlap"], r0["key"], d["tracks"][1],
                          d["normals"], d["frames"])
    return r0, r1


def test_frame_noise_reaches_the_window_task_with_the_window_start(store_copy):
    """``--set sampler.noise=frame``: another windows key, and each stored window records that its
    noise was drawn per frame from its first frame (the task passes ``start``)."""
    d = store_copy
    base = RunSettings.from_dict(d["settings"])
    s = RunSettings.from_dict(d["settings"])
    s.config = s.method().override({"sampler.noise": "frame", "preset": "baseline", "scale.enabled": False,
                                    "geometry.enabled": False}).to_dict()
    windows = d["windows"][:2]
    wset = tasks.windows_key(s, d["frames"], windows, d["tracks_set"], d["normals"])
    assert wset != tasks.windows_key(base, d["frames"], windows, d["tracks_set"], d["normals"])
    r0, r1 = _first_two_windows(d, s, wset)
    v = DepthStore.open(d["store"]).video(d["video_id"])
    info = v.record(r1["path"])["info"]
    assert info["noise"] == "frame" and info["start"] == windows[1][0] > 0


def test_known_cameras_windows_read_the_input_poses(store_copy):
    """``known-cameras``: the window task reads the decoded poses and tracks, anchors each window and
    records the one map the first window fixed; a decode without poses is refused with one line."""
    d = store_copy
    s = small_settings(d["store"], preset="known-cameras")
    # the test scene's 12-frame windows have little baseline: accept rays 0.5 degrees apart
    s.config = s.method().override({"post.anchor_min_parallax_deg": 0.5, "post.anchor_min_points": 4}).to_dict()
    windows = d["windows"][:2]
    wset = tasks.windows_key(s, d["frames"], windows, d["tracks_set"], d["normals"])
    base = small_settings(d["store"], preset="baseline")
    assert wset != tasks.windows_key(base, d["frames"], windows, d["tracks_set"], d["normals"])
    r0, r1 = _first_two_windows(d, s, wset)
    v = DepthStore.open(d["store"]).video(d["video_id"])
    a0, a1 = (v.record(r["path"])["info"]["post"]["anchor"] for r in (r0, r1))
    assert a0["anchored"] and a1["anchored"] and a0["triangulated"] > 0, (a0, a1)
    assert a1["map"] == a0["map"]
    assert a0["geometry"]["poses_from"] == a1["geometry"]["poses_from"] == "input"  # the post geometry used the poses
    assert d["frames"]["has_gt_poses"]
    no_poses = {**d["frames"], "has_gt_poses": False}
    with pytest.raises(ValueError, match="needs the input's camera poses .* and this input has none"):
        tasks.denoise.fn(s.to_dict(), d["video_id"], wset + "-other", 0, windows[0], 0, None, d["tracks"][0],
                         d["normals"], no_poses)


def test_known_cameras_flow_refuses_a_video_without_poses(prefect_harness, scene_folder, tmp_path):
    import shutil

    from depthsync_flows.video import video_flow

    from depthsync_tasks.inputs import InputError

    src = tmp_path / "room"
    shutil.copytree(scene_folder, src)
    (src / "poses.txt").unlink()
    s = small_settings(tmp_path / "store.zarr", preset="known-cameras")
    with pytest.raises(InputError, match="post.anchor \\(preset 'known-cameras'\\) needs the input's camera poses"):
        video_flow(str(src), s.to_dict(), name="room-no-poses")


def test_odometry_windows_carry_the_odometry_version_in_their_key(decoded_store, monkeypatch):
    """A change to what the odometry returns (``ODOMETRY_VERSION``) gives ``post.anchor_cameras=tracks``
    windows new keys, and no other configuration's."""
    import depthsync_tasks.geometry.odometry as odometry

    d = decoded_store
    known = small_settings(d["store"], preset="known-cameras")
    odo = small_settings(d["store"], preset="known-cameras")
    odo.config = odo.method().override({"post.anchor_cameras": "tracks"}).to_dict()
    before = {name: _keys(s, d)["windows"] for name, s in (("odo", odo), ("known", known))}
    monkeypatch.setattr(odometry, "ODOMETRY_VERSION", odometry.ODOMETRY_VERSION + "-next")
    assert _keys(odo, d)["windows"] != before["odo"]
    assert _keys(known, d)["windows"] == before["known"]
