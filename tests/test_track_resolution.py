"""``track_resolution``: the tracker sees the input at another resolution than the processing one,
and its points come back in processing-resolution pixels (``flows/tasks/tracks.py``)."""
from __future__ import annotations

import functools

import numpy as np
import pytest
from conftest import SMALL, small_settings
from depthsync_flows import tasks
from depthsync_flows.cli.common import UsageError, parse_track_resolution
from depthsync_flows.tasks.tracks import to_processing_pixels
from depthsync_storage import DepthStore

from depthsync_tasks.inputs.synthetic import render_scene
from depthsync_tasks.inputs.synthetic.render import true_correspondences
from depthsync_tasks.method.windows import plan_windows
from depthsync_tasks.protocols import Tracks
from depthsync_tasks.tracking.opencv import endpoint_errors

UP = 3  # the source is rendered at 3x the processing resolution


@pytest.fixture(scope="module")
def sharp_source(tmp_path_factory):
    """One scene rendered at 3x the processing resolution (the input) and at it (the truth)."""
    root = tmp_path_factory.mktemp("sharp")
    hi = render_scene(seed=3, num_frames=SMALL["frames"], height=SMALL["height"] * UP, width=SMALL["width"] * UP)
    lo = render_scene(seed=3, num_frames=SMALL["frames"], height=SMALL["height"], width=SMALL["width"])
    assert np.allclose(hi.poses, lo.poses)
    hi.write_folder(root / "hi")
    store = root / "store.zarr"
    vid = DepthStore.open(store).claim_video("hi", str(root / "hi"))
    s = small_settings(store)
    frames = tasks.decode_frames.fn(s.to_dict(), str(root / "hi"), vid)
    assert (frames["height"], frames["width"]) == (SMALL["height"], SMALL["width"])
    windows = plan_windows(frames["frames"], SMALL["window"], SMALL["overlap"])
    return {"store": store, "video_id": vid, "frames": frames, "windows": windows, "source": str(root / "hi"),
            "truth": lo}


def _tracks(d, **changes):
    s = small_settings(d["store"], tracker={"kind": "tracker", "name": "dis", "options": {}}, **changes)
    tset = tasks.tracks_key(s, d["frames"], d["windows"])
    ref = tasks.track_window.fn(s.to_dict(), d["video_id"], tset, 0, d["windows"][0], d["frames"], d["source"])
    v = DepthStore.open(d["store"]).video(d["video_id"])
    return tset, ref, v.read(f"{ref['path']}/points"), v.read(f"{ref['path']}/visible"), v.read_attrs(ref["path"])


def test_pixel_centres_map_to_pixel_centres():
    pts = np.array([[[0.0, 0.0], [5.0, 2.0]]])
    lo = to_processing_pixels(pts * 3 + 1.0, (30, 60), (10, 20))  # centre of pixel x maps from 3x + 1
    np.testing.assert_allclose(lo, pts, atol=1e-6)
    np.testing.assert_allclose(to_processing_pixels([[[-0.5, -0.5]]], (30, 60), (10, 20)), [[[-0.5, -0.5]]])


def test_native_tracks_come_back_in_processing_pixels_and_are_more_precise(sharp_source):
    d = sharp_source
    key_p, ref_p, pts_p, vis_p, attrs_p = _tracks(d)
    key_n, ref_n, pts_n, vis_n, attrs_n = _tracks(d, track_resolution="native")
    assert key_n != key_p and ref_n["path"] != ref_p["path"]
    assert attrs_p["track_resolution"] == [SMALL["height"], SMALL["width"]]
    assert attrs_n["track_resolution"] == [SMALL["height"] * UP, SMALL["width"] * UP]
    assert pts_n.shape[1:] == pts_p.shape[1:] == (d["windows"][0][1] - d["windows"][0][0], 2)
    seen = pts_n[vis_n]
    assert seen[:, 0].min() >= -0.5 and seen[:, 0].max() <= SMALL["width"] - 0.5
    assert seen[:, 1].min() >= -0.5 and seen[:, 1].max() <= SMALL["height"] - 0.5
    truth = functools.partial(true_correspondences, d["truth"])
    err_p = endpoint_errors(Tracks(points=pts_p, visible=vis_p), truth)
    err_n = endpoint_errors(Tracks(points=pts_n, visible=vis_n), truth)
    assert len(err_p) > 100 and len(err_n) > 100
    # the same tracker on the source's pixels: errors (in processing pixels) well below the processing run's
    assert np.median(err_n) < 0.7 * np.median(err_p), (np.median(err_n), np.median(err_p))
    # cached on the second call, under its own key
    again = _tracks(d, track_resolution="native")
    assert again[1]["cached"] and again[0] == key_n


def test_a_given_tracking_size_and_its_key(sharp_source):
    d = sharp_source
    key_n = _tracks(d, track_resolution="native")[0]
    key_2, _, _, _, attrs = _tracks(d, track_resolution=[SMALL["height"] * 2, SMALL["width"] * 2])
    assert attrs["track_resolution"] == [SMALL["height"] * 2, SMALL["width"] * 2] and key_2 != key_n
    # "x2": twice the processing resolution, the same frames as the size it names, under its own key
    key_x2, _, _, _, attrs = _tracks(d, track_resolution="x2")
    assert attrs["track_resolution"] == [SMALL["height"] * 2, SMALL["width"] * 2] and key_x2 not in (key_2, key_n)


def test_track_size():
    from depthsync_flows.tasks.tracks import track_size

    assert track_size("native", (96, 128)) is None
    assert track_size("x4", (96, 128)) == (384, 512) and track_size("x1", (30, 40)) == (30, 40)
    assert track_size([480, 640], (96, 128)) == (480, 640) and track_size([None, 640], (96, 128)) == 640
    with pytest.raises(ValueError, match="track_resolution 'x0': expected native, xN"):
        track_size("x0", (96, 128))


def test_track_resolution_without_the_source_is_refused(sharp_source):
    d = sharp_source
    s = small_settings(d["store"], track_resolution="native")
    with pytest.raises(ValueError, match="needs the input's path"):
        tasks.track_window.fn(s.to_dict(), d["video_id"], tasks.tracks_key(s, d["frames"], d["windows"]), 0,
                              d["windows"][0], d["frames"])


def test_parse_track_resolution():
    assert parse_track_resolution(None) is None and parse_track_resolution("processing") is None
    assert parse_track_resolution("native") == "native"
    assert parse_track_resolution("480x640") == [480, 640] and parse_track_resolution("640") == [None, 640]
    assert parse_track_resolution("x4") == "x4" and parse_track_resolution(" X2 ") == "x2"
    for bad in ("big", "x0", "x17", "4x"):
        with pytest.raises(UsageError, match=f"--track-resolution '{bad}': expected processing, native, xN"):
            parse_track_resolution(bad)


@pytest.mark.parametrize("argv, expected", [
    ([], ("lk", {}, None)),
    (["--preset", "tracked-cameras"], ("dis", {"grid_spacing": 16, "border": 16}, "x4")),
    (["--preset", "tracked-cameras", "--tracker-option", "grid_spacing=8"],
     ("dis", {"grid_spacing": 8, "border": 16}, "x4")),
    (["--preset", "tracked-cameras", "--tracker", "lk"], ("lk", {}, "x4")),
    (["--preset", "tracked-cameras", "--track-resolution", "processing"],
     ("dis", {"grid_spacing": 16, "border": 16}, None)),
    (["--preset", "known-cameras", "--track-resolution", "native"], ("lk", {}, "native")),
])
def test_a_preset_brings_its_tracker_unless_the_command_line_names_one(argv, expected):
    import argparse

    from depthsync_flows.cli.common import add_run_options, run_defaults

    p = argparse.ArgumentParser()
    add_run_options(p)
    args = p.parse_args(argv)
    name, opts, res = run_defaults(args, args.preset or "paper")
    assert (name, {k: int(v) for k, v in opts.items()}, res) == expected
