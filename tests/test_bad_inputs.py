"""Bad inputs through the command line, as a table: input -> exit status -> the one line.

Most cases fail before any flow starts (``cli.main`` in-process); the plugin failures run a real
flow on the shared scene; SIGTERM and SIGINT interrupt a real ``depthsync run`` during a window.
Throughout, the good result already in the store (the session's ``flow_run``) stays complete and
byte-identical, and nothing prints a traceback.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import prefect  # noqa: F401  (Prefect configures logging on import: at collection, not inside a case)
import pytest
from conftest import BIN
from depthsync_flows import cli, components
from depthsync_plugins import Registration, get_plugin_manager, get_registry, hookimpl
from depthsync_plugins.manager import DISABLE_AUTOLOAD_ENV

from depthsync_tasks.method.config import RANGES, Config, leaf_keys
from depthsync_tasks.protocols import Tracks


def _write_video(path: Path, n: int = 40) -> None:
    import av

    c = av.open(str(path), "w", options={"movflags": "faststart"})  # index first: it survives truncation
    s = c.add_stream("mpeg4", rate=10)
    s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
    rng = np.random.default_rng(0)
    for _ in range(n):
        for p in s.encode(av.VideoFrame.from_ndarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                                                     format="rgb24")):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
    c.close()


def _generic(folder: Path, scene: Path) -> Path:
    shutil.copytree(scene, folder)
    return folder


@pytest.fixture(scope="module")
def bad(tmp_path_factory, scene_folder):
    """Every bad input of the table, made once."""
    import cv2

    d = tmp_path_factory.mktemp("bad")
    (d / "empty.mp4").write_bytes(b"")
    (d / "corrupt.mp4").write_bytes(b"\x00\x01garbage" * 500)
    (d / "noframes").mkdir()
    (d / "noframes" / "notes.txt").write_text("no images here")
    (d / "cfg.json").write_text("{ not json")
    (d / "cfg_badkey.toml").write_text("[window]\nsise = 3\n")
    (d / "cfg_range.toml").write_text("[scale]\nmax_iters = -3\n")
    (d / "a_file").write_text("x")
    # ground truth that is not finite
    for name, value in (("nanposes", "nan"), ("infposes", "inf")):
        f = _generic(d / name, scene_folder)
        lines = (f / "poses.txt").read_text().splitlines()
        lines[2] = " ".join([value] + lines[2].split()[1:])
        (f / "poses.txt").write_text("\n".join(lines) + "\n")
    f = _generic(d / "nanintrinsics", scene_folder)
    (f / "intrinsics.txt").write_text("nan 60 32 32\n")
    # frames found wrong by their headers
    f = _generic(d / "mixedsizes", scene_folder)
    frames = sorted((f / "rgb").iterdir())
    cv2.imwrite(str(frames[5]), np.zeros((32, 48, 3), np.uint8))
    f = _generic(d / "textpng", scene_folder)
    sorted((f / "rgb").iterdir())[3].write_text("this is not an image")
    f = _generic(d / "depth8bit", scene_folder)
    cv2.imwrite(str(sorted((f / "depth").iterdir())[4]), np.zeros((64, 64), np.uint8))
    # a TUM folder with a corrupt (cut) depth PNG, and NaN in its ground truth
    for name in ("tumcorrupt", "tumnan"):
        t = d / name
        (t / "rgb").mkdir(parents=True)
        (t / "depth").mkdir()
        rgb, dep, gt = [], [], []
        for i in range(4):
            cv2.imwrite(str(t / "rgb" / f"{i}.png"), np.full((48, 64, 3), 40 * i, np.uint8))
            cv2.imwrite(str(t / "depth" / f"{i}.png"), np.full((48, 64), 5000, np.uint16))
            rgb.append(f"{i * 0.1:.1f} rgb/{i}.png")
            dep.append(f"{i * 0.1:.1f} depth/{i}.png")
            gt.append(f"{i * 0.1:.1f} 0 0 {i * 0.01} 0 0 0 1")
        (t / "rgb.txt").write_text("\n".join(rgb) + "\n")
        (t / "depth.txt").write_text("\n".join(dep) + "\n")
        (t / "groundtruth.txt").write_text("# ground truth\n" + "\n".join(gt) + "\n")
    data = (d / "tumcorrupt" / "depth" / "2.png").read_bytes()
    (d / "tumcorrupt" / "depth" / "2.png").write_bytes(data[: len(data) // 2])
    (d / "tumnan" / "groundtruth.txt").write_text((d / "tumnan" / "groundtruth.txt").read_text().replace(
        "0.2 0 0 0.02", "0.2 0 0 nan"))
    # 7-Scenes with a non-finite pose
    s = d / "sevennan"
    s.mkdir()
    for i in range(3):
        cv2.imwrite(str(s / f"frame-{i:06d}.color.png"), np.full((48, 64, 3), 50, np.uint8))
        pose = np.eye(4)
        (s / f"frame-{i:06d}.pose.txt").write_text("\n".join(" ".join(str(v) for v in row) for row in pose) + "\n")
    (s / "frame-000001.pose.txt").write_text("1 0 0 0\n0 1 0 inf\n0 0 1 0\n0 0 0 1\n")
    # a video whose index survives truncation
    _write_video(d / "full.mp4")
    data = (d / "full.mp4").read_bytes()
    (d / "truncated.mp4").write_bytes(data[: int(len(data) * 0.45)])
    return d


# ---------------------------------------------------------------- plugins misbehaving on purpose
class _Raising:
    name, version = "farneback", "0.3.0"

    def track(self, rgb):
        raise RuntimeError("optical flow diverged")


class _WrongLength:
    name, version = "short", "1"

    def track(self, rgb):
        t = rgb.shape[0] - 1
        return Tracks(np.zeros((5, t, 2), np.float32), np.ones((5, t), bool))


class _NaNTracks:
    name, version = "nan-tracks", "1"

    def track(self, rgb):
        p = np.full((3, rgb.shape[0], 2), 5.0, np.float32)
        p[1, 2] = np.nan
        return Tracks(p, np.ones(p.shape[:2], bool))


class _LongNormals:
    name, version = "long-normals", "1"

    def estimate(self, rgb):
        import torch

        t, _, h, w = rgb.shape
        n = torch.zeros(t, 3, h, w)
        n[:, 2] = -2.0
        return n


class _NoSchedule:
    name, version = "no-schedule", "1"
    output_space, invariance = "disparity", "affine"
    latent_channels, latent_scale, resolution_multiple, default_resolution = 1, 8, 8, (64, 64)

    def __init__(self, **options):
        pass

    def encode_condition(self, rgb): ...
    def predict_clean(self, z, sigma, cond): ...
    def encode(self, values): ...
    def decode(self, latents): ...


class _Misbehaving:
    """A third-party plugin, registered by hand, offering all of the above."""

    @hookimpl
    def depthsync_register_trackers(self):
        return [Registration("farneback", "0.3.0", _Raising), Registration("short", "1", _WrongLength),
                Registration("nan-tracks", "1", _NaNTracks), Registration("lk", "9.9", _Raising)]

    @hookimpl
    def depthsync_register_normal_estimators(self):
        return [Registration("long-normals", "1", _LongNormals)]

    @hookimpl
    def depthsync_register_models(self):
        return [Registration("no-schedule", "1", _NoSchedule)]


@pytest.fixture
def misbehaving(monkeypatch):
    """The process registry with the misbehaving plugin added (its ``lk`` clashes with the built-in)."""
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    components.clear()
    monkeypatch.setattr(components, "_REGISTRY", get_registry(get_plugin_manager(extra=[_Misbehaving()])))
    yield
    components.clear()


# ---------------------------------------------------------------- the good result that must not change
def _snapshot(store: str) -> dict[str, str]:
    out = {}
    for root, _, files in os.walk(store):
        for f in files:
            p = os.path.join(root, f)
            out[os.path.relpath(p, store)] = hashlib.sha256(Path(p).read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def good(flow_run):
    """The session's good result and a snapshot of every file of its store, taken before any case."""
    return {**flow_run, "snapshot": _snapshot(flow_run["store"])}


#: the flow_run's settings on the command line (so its decode, normals and tracks are reused)
SMALL_RUN = ["--model", "toy-svd", "--resolution", "64x64", "--window", "12", "--overlap", "4",
             "--set", "scale.lr_mode=contraction"]

#: (case, argv, exit status, what the one line says); {d} bad inputs, {scene} the good scene, {store} its store
TABLE = [
    ("missing-input", ["run", "{d}/missing.mp4"], 2, ["missing.mp4", "does not exist", "expected"]),
    ("empty-video", ["run", "{d}/empty.mp4"], 2, ["empty.mp4", "expected"]),
    ("corrupt-video", ["run", "{d}/corrupt.mp4"], 2, ["corrupt.mp4", "expected"]),
    ("folder-without-frames", ["run", "{d}/noframes"], 2, ["noframes", "expected"]),
    ("unknown-model", ["run", "{scene}", "--model", "nosuchmodel"], 2, ["--model 'nosuchmodel'", "expected one of"]),
    ("unknown-tracker", ["run", "{scene}", "--tracker", "nosuch"], 2, ["--tracker 'nosuch'", "expected one of", "lk"]),
    ("unknown-normals", ["run", "{scene}", "--normals", "nosuch"], 2, ["--normals 'nosuch'", "expected one of"]),
    ("unknown-preset", ["run", "{scene}", "--preset", "nosuch"], 2, ["--preset", "'nosuch'", "expected one of"]),
    ("bad-resolution", ["run", "{scene}", "--resolution", "64by64"], 2, ["--resolution '64by64'", "expected HxW"]),
    ("huge-resolution", ["run", "{scene}", "--resolution", "10000x10000"], 2,
     ["--resolution 10000x10000", "would need about", "GiB of memory", "is available"]),
    ("zero-stride", ["run", "{scene}", "--stride", "0"], 2, ["--stride '0'", "expected an integer >= 1"]),
    ("bad-max-frames", ["run", "{scene}", "--max-frames", "many"], 2, ["--max-frames 'many'", "expected an integer"]),
    ("overlap-not-below-window", ["run", "{scene}", "--window", "8", "--overlap", "8"], 2,
     ["--overlap 8", "window size 8"]),
    ("unknown-config-key", ["run", "{scene}", "--set", "window.sise=3"], 2,
     ["window.sise", "unknown configuration key"]),
    ("wrong-type", ["run", "{scene}", "--set", "window.size=big"], 2, ["window.size", "expects int"]),
    ("set-without-value", ["run", "{scene}", "--set", "nonsense"], 2, ["--set 'nonsense'", "KEY=VALUE"]),
    ("negative-max-iters", ["run", "{scene}", "--set", "scale.max_iters=-3"], 2,
     ["--set 'scale.max_iters=-3'", "expects a value in [0, 10000000], got -3"]),
    ("decay-above-one", ["run", "{scene}", "--set", "scale.decay=1.5"], 2, ["scale.decay", "in (0, 1]", "1.5"]),
    ("beta-of-one", ["run", "{scene}", "--set", "geometry.betas=[0.9, 1.0]"], 2, ["geometry.betas", "in [0, 1)"]),
    ("zero-steps", ["run", "{scene}", "--set", "sampler.num_steps=0"], 2, ["sampler.num_steps", "in [1, 1000]"]),
    ("nan-early-stop", ["run", "{scene}", "--set", "scale.early_stop=nan"], 2, ["scale.early_stop", ">= 0", "nan"]),
    ("negative-lr", ["run", "{scene}", "--set", 'scale.lr={{"-1": -5}}'], 2, ["scale.lr", "values in (0"]),
    ("unknown-lr-mode", ["run", "{scene}", "--set", "scale.lr_mode=fast"], 2, ["scale.lr_mode", "paper, contraction"]),
    ("too-few-pnp-points", ["run", "{scene}", "--set", "geometry.pnp_min_points=2"], 2,
     ["geometry.pnp_min_points", "[4,"]),
    ("config-out-of-range", ["run", "{scene}", "--config", "{d}/cfg_range.toml"], 2,
     ["cfg_range.toml", "scale.max_iters", "-3"]),
    # keys that contradict each other (config_conflict): refused before any flow starts too
    ("fusion-with-input-poses", ["run", "{scene}", "--preset", "known-cameras", "--set", "stitch.scale_fusion=10"], 2,
     ["stitch.scale_fusion=10", "post.anchor_cameras='tracks'"]),
    ("refinement-without-coarse-grid", ["run", "{scene}", "--set", "geometry.refine_iters=5"], 2,
     ["geometry.refine_iters=5", "geometry.resolution_factor > 1"]),
    ("bad-tracker-option", ["run", "{scene}", "--tracker-option", "bogus=1"], 2,
     ["tracker 'lk' rejected its options", "bogus"]),
    ("bad-normals-option", ["run", "{scene}", "--normals", "depthsync-small-normals", "--normals-option", "bogus=1"], 2,
     ["normal estimator 'depthsync-small-normals' rejected its options", "bogus"]),
    ("missing-weights-file", ["run", "{scene}", "--model-option", "weights=/nonexistent"], 2,
     ["--model-option", "weights", "/nonexistent", "not found"]),
    ("config-not-json", ["run", "{scene}", "--config", "{d}/cfg.json"], 2, ["cfg.json", "not valid JSON"]),
    ("config-unknown-key", ["run", "{scene}", "--config", "{d}/cfg_badkey.toml"], 2,
     ["cfg_badkey.toml", "window.sise"]),
    ("config-missing", ["run", "{scene}", "--config", "{d}/none.json"], 2, ["none.json", "no such file"]),
    ("store-is-a-file", ["run", "{scene}", "--store", "{d}/a_file"], 2, ["a_file", "is a file"]),
    ("unknown-runner", ["run", "{scene}", "--runner", "spark"], 2, ["--runner 'spark'", "expected local, dask"]),
    ("nan-in-poses", ["run", "{d}/nanposes"], 2, ["nanposes/poses.txt:3:", "non-finite", "expected a finite"]),
    ("inf-in-poses", ["run", "{d}/infposes"], 2, ["infposes/poses.txt:3:", "non-finite"]),
    ("nan-intrinsics", ["run", "{d}/nanintrinsics"], 2, ["intrinsics.txt", "non-finite intrinsics"]),
    ("nan-in-tum-groundtruth", ["run", "{d}/tumnan"], 2, ["groundtruth.txt:4:", "non-finite"]),
    ("inf-in-7scenes-pose", ["run", "{d}/sevennan"], 2, ["frame-000001.pose.txt:2:", "non-finite"]),
    ("mixed-image-sizes", ["run", "{d}/mixedsizes"], 2,
     ["mixedsizes/rgb/", "colour frame of shape (32, 48)", "expected (64, 64)"]),
    ("text-file-named-png", ["run", "{d}/textpng"], 2, ["textpng/rgb/", "not a PNG or JPEG image"]),
    ("8-bit-depth-png", ["run", "{d}/depth8bit"], 2, ["depth8bit/depth/", "single-channel 16-bit PNG"]),
    ("corrupt-tum-depth-png", ["run", "{d}/tumcorrupt"], 2, ["tumcorrupt/depth/2.png", "truncated or corrupt PNG"]),
    ("truncated-video-strict", ["run", "{d}/truncated.mp4", "--strict"], 2,
     ["truncated.mp4", "states 40 frames but decoding ended after", "--strict"]),
    ("glob-matches-nothing", ["collection", "{d}/nothing*.mp4"], 2, ["nothing*.mp4", "matches no file"]),
    ("collection-without-frames", ["collection", "{d}/noframes"], 2, ["noframes", "holds no frames"]),
    ("eval-missing-store", ["eval", "{d}/missing.zarr"], 2, ["missing.zarr", "no such folder"]),
    ("eval-unknown-video", ["eval", "{store}", "--video", "nosuch"], 2, ["no video 'nosuch'"]),
    ("status-missing-store", ["status", "{d}/missing.zarr"], 2, ["missing.zarr", "no such folder"]),
    ("status-unknown-video", ["status", "{store}", "--video", "nosuch"], 2, ["no video 'nosuch'"]),
    ("prune-unknown-video", ["prune", "{store}", "--video", "nosuch"], 2, ["no video 'nosuch'"]),
    ("prune-unknown-policy", ["prune", "{store}", "--keep", "all"], 2, ["--keep", "'all'"]),
    ("run-without-input", ["run"], 2, ["input"]),
    ("unknown-command", ["frobnicate"], 2, ["frobnicate"]),
    # the misbehaving plugin (registered for these cases)
    ("name-clash-used", ["run", "{scene}", "--tracker", "lk"], 3,
     ["tracker name 'lk' is registered twice", "'depthsync.builtin' (depthsync ", "'_Misbehaving' (test_bad_inputs)"]),
    ("model-without-schedule", ["run", "{scene}", "--model", "no-schedule", "--model-option", "x=1"], 2,
     ["--model 'no-schedule'", "does not satisfy BaseDepthModel", "schedule"]),
    # inside the flow: the plugin fails, exit 3, one line naming plugin, package and video
    ("tracker-raises", ["run", "{scene}", *SMALL_RUN, "--tracker", "farneback"], 3,
     ["tracker 'farneback' (package ", "failed on video room: RuntimeError: optical flow diverged"]),
    ("tracks-of-wrong-length", ["run", "{scene}", *SMALL_RUN, "--tracker", "short"], 3,
     ["tracker 'short' (package ", "failed on video room:", "expected [N, 12, 2]"]),
    ("tracks-not-finite", ["run", "{scene}", *SMALL_RUN, "--tracker", "nan-tracks"], 3,
     ["tracker 'nan-tracks'", "non-finite point coordinates"]),
    ("normals-not-unit", ["run", "{scene}", *SMALL_RUN, "--tracker", "dis", "--normals", "long-normals"], 3,
     ["normal estimator 'long-normals'", "failed on video room:", "expected unit vectors"]),
]
_PLUGIN_CASES = {"name-clash-used", "model-without-schedule", "tracker-raises", "tracks-of-wrong-length",
                 "tracks-not-finite", "normals-not-unit"}


def test_the_table_is_large_enough():
    assert len(TABLE) >= 40 and len({c[0] for c in TABLE}) == len(TABLE)


@pytest.mark.parametrize("case, argv, status, expected", TABLE, ids=[c[0] for c in TABLE])
def test_bad_input_is_one_line(case, argv, status, expected, bad, good, scene_folder, tmp_path, capsys, request):
    if case in _PLUGIN_CASES:
        request.getfixturevalue("misbehaving")
        assert "registered twice" in capsys.readouterr().err  # the clash is announced when the plugins load
    if status == 3:
        request.getfixturevalue("prefect_harness")
        _console_to_capsys()
    argv = [a.format(d=bad, scene=scene_folder, store=good["store"]) for a in argv]
    if argv[0] in ("run", "collection") and "--store" not in argv and len(argv) > 1:
        argv += ["--store", good["store"]]  # every case aims at the store holding the good result
    t0 = time.perf_counter()
    rc = cli.main(argv)
    out = capsys.readouterr()
    assert "Traceback" not in out.err and "Traceback" not in out.out, out.err[-3000:]
    errors = [ln for ln in out.err.splitlines() if ln.startswith("depthsync: error: ")]
    assert len(errors) == 1, out.err[-3000:]
    line = errors[0]
    if status == 2:  # checked before any flow starts: that line is all there is
        assert [ln for ln in out.err.splitlines() if ln.strip()] == [line]
        assert time.perf_counter() - t0 < 30
    else:
        assert out.err.rstrip().splitlines()[-1] == line
    assert rc == status, line
    for text in expected:
        assert text in line, line


def _console_to_capsys() -> None:
    """Prefect's console handlers hold the stderr of the test that configured them (closed by now
    under capsys): point them at this test's."""
    import logging

    for lg in [logging.getLogger()] + [v for k, v in logging.Logger.manager.loggerDict.items()
                                       if isinstance(v, logging.Logger) and k.startswith("prefect")]:
        for h in lg.handlers:
            if not type(h).__module__.startswith("prefect"):
                continue
            if getattr(getattr(h, "stream", None), "closed", False):
                h.stream = sys.stderr  # (setStream would flush the closed one)
            if hasattr(getattr(h, "console", None), "file"):  # Prefect's rich console handler
                h.console.file = sys.stderr


def test_a_plugin_failure_is_never_stored_as_complete(good, scene_folder, misbehaving, prefect_harness, capsys):
    """The tracker returning tracks of the wrong length fails the same way again: its result was
    never written as complete (before, a rerun failed later, in the window task)."""
    _console_to_capsys()
    argv = ["run", str(scene_folder), *SMALL_RUN, "--tracker", "short", "--store", good["store"]]
    for _ in range(2):
        assert cli.main(argv) == 3
        assert "tracker 'short'" in capsys.readouterr().err.splitlines()[-1]
    from depthsync_storage import DepthStore

    v = DepthStore.open(good["store"]).video("room")
    for key in v.children("tracks"):
        for w in v.children(f"tracks/{key}"):
            rec = v.record(f"tracks/{key}/{w}")
            assert rec is None or (rec.get("plugins") or {}).get("tracker", {}).get("name") != "short"


def test_debug_shows_the_traceback(monkeypatch, capsys):
    from depthsync_plugins import PluginFailure

    def fails(args):
        raise PluginFailure("tracker 'x' (package p 1) failed on video v: boom", "tracker", "x", "p 1", "v")

    monkeypatch.setitem(cli.COMMANDS, "presets", fails)
    assert cli.main(["presets"]) == 3
    assert capsys.readouterr().err == "depthsync: error: tracker 'x' (package p 1) failed on video v: boom\n"
    with pytest.raises(PluginFailure):
        cli.main(["presets", "--debug"])


def test_truncated_video_warns_with_both_numbers(bad, caplog):
    from depthsync_tasks.inputs import check_input, open_input

    vi = open_input(bad / "truncated.mp4")
    assert vi.num_frames < 40
    msgs = [r.getMessage() for r in caplog.records if "states 40 frames" in r.getMessage()]
    assert msgs == [f"depthsync: warning: {bad / 'truncated.mp4'}: the container states 40 frames but decoding ended "
                    f"after {vi.num_frames} (truncated or damaged file)"]
    assert check_input(bad / "full.mp4") == [] and open_input(bad / "full.mp4").num_frames == 40
    assert len(check_input(bad / "truncated.mp4")) == 1


def test_truncated_video_streams_what_decodes_and_the_decode_is_trimmed(bad, tmp_path):
    """Streamed, a damaged video is pre-sized from its packets and trimmed to what decoded."""
    from conftest import small_settings
    from depthsync_flows import tasks
    from depthsync_storage import DepthStore

    from depthsync_tasks.inputs import open_input

    eager = open_input(bad / "truncated.mp4")
    lazy = open_input(bad / "truncated.mp4", lazy=True)
    np.testing.assert_array_equal(np.concatenate([c for _, c in lazy.frames.chunks(8)]), eager.frames)
    assert lazy.frames.decoded == eager.num_frames and "states 40 frames" in lazy.frames.warning
    store = tmp_path / "s.zarr"
    s = small_settings(store, resolution=[32, 32])
    vid = DepthStore.open(store).claim_video("t", str(bad / "truncated.mp4"))
    ref = tasks.decode_frames.fn(s.to_dict(), str(bad / "truncated.mp4"), vid)
    v = DepthStore.open(store).video(vid)
    assert ref["frames"] == eager.num_frames
    assert v.record(f"{ref['path']}/frames")["shape"] == [eager.num_frames, 32, 32, 3]
    assert tasks.decode_frames.fn(s.to_dict(), str(bad / "truncated.mp4"), vid)["cached"]


def test_resolution_rounding_is_announced_once(scene_folder, tmp_path, capsys, monkeypatch):
    seen = {}

    def stop(source, settings, name, always_flow=False):
        seen["settings"] = settings
        raise cli.UsageError("stopped before the flow")

    monkeypatch.setattr("depthsync_flows.cli.run.run_one", stop)
    assert cli.main(["run", str(scene_folder), "--resolution", "100x130", "--store", str(tmp_path / "s.zarr")]) == 2
    err = capsys.readouterr().err.splitlines()
    notes = [ln for ln in err if "rounded" in ln]
    assert notes == ["depthsync: note: --resolution 100x130 rounded to 96x128 (base model 'depthsync-small' needs "
                     "multiples of 32)"] or (len(notes) == 1 and "rounded to" in notes[0])
    assert seen["settings"]["resolution"] == [100, 130]


def test_every_configuration_value_has_a_declared_range():
    assert set(leaf_keys()) <= set(RANGES), set(leaf_keys()) - set(RANGES)
    from depthsync_tasks.method.presets import presets

    for name, cfg in presets().items():  # every preset lies inside the ranges
        assert Config.from_dict(cfg.to_dict()).to_dict() == cfg.to_dict(), name


def test_plugins_check_and_broken_listing(misbehaving, capsys):
    assert cli.main(["plugins", "--check", "--json"]) == 3  # a clash and a protocol violation among them
    rows = json.loads(capsys.readouterr().out)
    by = {(r["kind"], r["name"], r["result"]) for r in rows}
    assert (("tracker", "dis", "ok") in by and ("tracker", "lk", "clash") in by
            and ("model", "no-schedule", "failed") in by)
    assert cli.main(["plugins", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert sum(1 for e in listed if e["name"] == "lk" and e["status"].startswith("clash")) == 2


@pytest.mark.parametrize("command", [["presets"], ["plugins"], ["eval", "{store}"]])
def test_trace_hooks_prints_for_every_command(command, good, monkeypatch, capsys):
    monkeypatch.setenv("DEPTHSYNC_TRACE_HOOKS", "1")
    components.clear()
    try:
        assert cli.main([c.format(store=good["store"]) for c in command]) == 0
    finally:
        components.clear()
    err = capsys.readouterr().err
    assert "depthsync: trace: hook: depthsync_register_trackers()" in err


# ---------------------------------------------------------------- SIGTERM / SIGINT during a window
@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_during_a_window_stops_within_seconds(sig, scene_folder, tmp_path, cli_env):
    import psutil

    src = tmp_path / "room"
    shutil.copytree(scene_folder, src)
    # geometry guidance made endless, so the signal lands inside the first window
    args = [str(BIN / "depthsync"), "run", str(src), "--store", str(tmp_path / "s.zarr"), *SMALL_RUN,
            "--set", "geometry.iters=1000000"]
    log = tmp_path / "stderr.txt"
    with open(log, "w") as err:
        proc = subprocess.Popen(args, env=cli_env, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL,
                                text=True)
    try:
        deadline = time.time() + 240
        while "progress: tracks 3/3" not in log.read_text():
            assert proc.poll() is None, log.read_text()[-3000:]
            assert time.time() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
        time.sleep(2.0)  # inside window 0's geometry guidance
        assert "progress: window 1/3" not in log.read_text()
        children = psutil.Process(proc.pid).children(recursive=True)
        t0 = time.time()
        proc.send_signal(sig)
        proc.wait(timeout=30)
        stopped = time.time() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = log.read_text()
    assert proc.returncode == 130, text[-3000:]
    assert stopped < 10, stopped
    assert "Traceback" not in text and "EventsWorker" not in text, text[-3000:]
    assert text.rstrip().splitlines()[-1] == (f"depthsync: interrupted by {sig.name}; finished results stay in the "
                                              "store, a rerun resumes")
    time.sleep(0.5)
    assert not [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]


# ---------------------------------------------------------------- and the good result never changed
def test_the_good_result_stayed_complete_and_byte_identical(good):
    from depthsync_storage import DepthStore

    now = _snapshot(good["store"])
    changed = [p for p, h in good["snapshot"].items() if now.get(p) != h]
    assert not changed, changed[:10]
    v = DepthStore.open(good["store"]).video(good["result"]["video"])
    assert v.record(good["result"]["stitched"])["complete"] is True


def test_collection_strict_stops_on_a_truncated_video_before_any_run(bad, tmp_path, capsys):
    from depthsync_flows.cli import main

    store = tmp_path / "strict.zarr"
    rc = main(["collection", str(bad / "full.mp4"), str(bad / "truncated.mp4"), "--store", str(store), "--strict"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("depthsync: error:")]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err
    assert "truncated.mp4" in lines[0] and "states 40 frames" in lines[0] and "--strict" in lines[0]
    from depthsync_storage import DepthStore

    assert DepthStore.open(str(store), mode="r").video_ids() == []  # nothing ran
