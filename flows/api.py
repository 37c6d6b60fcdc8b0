"""The Python entry point: DepthSync on one video from a notebook or a script.

    from depthsync_flows import api

    result = api.run("clip.mp4", preset="fast")        # nothing kept on disk
    result.depth                                       # [T,H,W] float32
    stored = api.run("clip.mp4", preset="fast", store="runs.zarr")
    again = api.open_result("runs.zarr", video="clip", preset="fast")

:func:`run` is ``depthsync run`` without the command line: the same settings (built and checked
by the command line's own parser, so every option means what it means there), the same tasks,
the same store layout and cache keys. With ``store=`` the results stay in that store and a rerun
computes nothing; without, the run goes through a temporary store that is removed once the
results are read into memory. The tasks run as plain functions (no Prefect server is started)
unless ``flow=True``, which runs them as the Prefect flow ``depthsync run`` starts.

Bad input (an unknown preset, a missing file, a bad option) raises :class:`RunError` with the
one line the command line prints.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = ["Result", "RunError", "open_result", "run"]


class RunError(ValueError):
    """Bad input to :func:`run` or :func:`open_result`: the message names it and what was expected."""


@dataclass
class Result:
    """One video's stitched result, in memory.

    ``depth`` ``[T,H,W]`` float32 at the processing resolution: relative depth (1 / disparity units,
    up to an unknown scale) unless ``meaning`` says metric; ``disparity`` ``[T,H,W]`` the model's
    stitched output when it predicts disparity (else None); ``intrinsics`` ``[3,3]`` at the
    processing resolution; ``metrics`` the evaluation's flat figures (``depth.abs_rel``,
    ``depth.delta1``, ``video.mfc.mfc``, ...) when the input carries ground-truth depth, else empty.
    ``store`` and ``path`` say where the result lives (None after a run without a store);
    ``summary`` is what ``depthsync run --json`` prints. ``metric_depth`` ``[T,H,W]``: a
    ``known-cameras`` result's depth in its cameras' units (no alignment: the anchoring's map inverted,
    ``metric_units``), metric when ``units`` says metres; None for the other presets.
    """

    video: str
    preset: str
    depth: np.ndarray
    disparity: np.ndarray | None
    intrinsics: np.ndarray
    metrics: dict[str, Any] = field(default_factory=dict)
    meaning: str = ""
    store: str | None = None
    path: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    metric_depth: np.ndarray | None = None
    units: str | None = None

    @property
    def frames(self) -> int:
        return int(self.depth.shape[0])


Options = Mapping[str, Any]


def run(
    video: str | os.PathLike[str] | np.ndarray,
    preset: str = "paper",
    *,
    store: str | os.PathLike[str] | None = None,
    name: str | None = None,
    model: str | None = None,
    model_options: Options | None = None,
    tracker: str | None = None,
    tracker_options: Options | None = None,
    normals: str | None = None,
    normals_options: Options | None = None,
    resolution: str | int | tuple[int, int] | None = None,
    window: int | None = None,
    overlap: int | None = None,
    stride: int | None = None,
    max_frames: int | None = None,
    config: Options | None = None,
    intrinsics: Any = None,
    fps: float | None = None,
    flow: bool = False,
) -> Result:
    """Consistent depth for one video with a preset; see the module docstring.

    Args:
        video: a video file, a sequence folder (TUM RGB-D, 7-Scenes, the generic ``rgb/ depth/``
            layout, plain images), or frames ``[T,H,W,3]`` uint8 (RGB).
        preset: a preset of ``depthsync presets`` (default ``paper``).
        store: a Zarr store (folder or fsspec URL) that keeps every result; None: nothing is kept.
        name: the video's name in the store (default: the file or folder name; ``frames`` for an array).
        model, tracker, normals: components by name (``depthsync plugins``), with their options.
        resolution: processing resolution ``"HxW"``, ``(H, W)`` or a width (default: the model's).
        window, overlap: window size and overlap in frames (default: the preset's).
        stride, max_frames: every n-th frame, at most this many frames.
        config: configuration overrides by dotted key (``{"geometry.iters": 40}``), as ``--set``.
        intrinsics: ``[3,3]`` pixel intrinsics of an array's frames (default: f = (w+h)/2).
        fps: the frame rate of an array's frames (recorded with the result; default 30).
        flow: run the tasks as the Prefect flow (a server is started unless ``PREFECT_API_URL`` is set).
    """
    from depthsync_flows.cli.common import UsageError

    with tempfile.TemporaryDirectory(prefix="depthsync-api-") as scratch:
        source = _source(video, name, intrinsics, fps, Path(scratch), keep=store is not None)
        store_url = os.fspath(store) if store is not None else os.path.join(scratch, "results.zarr")
        argv = ["run", source, "--store", store_url, "--preset", str(preset)]
        argv += _options(model=model, model_options=model_options, tracker=tracker, tracker_options=tracker_options,
                         normals=normals, normals_options=normals_options, resolution=resolution, window=window,
                         overlap=overlap, stride=stride, max_frames=max_frames, config=config)
        try:
            summary = _run_argv(argv, name, flow)
        except UsageError as exc:
            raise RunError(str(exc)) from None
        result = _read(summary["store"], summary["video"], summary["stitched"], summary)
        if store is None:
            result.store = result.path = None
        return result


def open_result(store: str | os.PathLike[str], video: str, preset: str | None = None) -> Result:
    """The latest finished result of ``video`` in ``store`` (of ``preset`` when given), by the
    video's name as ``depthsync status`` lists it; no hash keys needed."""
    from depthsync_storage import DepthStore, StoreError, layout

    url = os.fspath(store)
    try:
        v = DepthStore.open(url, mode="r").video(layout.sanitise_name(str(video)))
    except StoreError as exc:
        raise RunError(str(exc)) from None
    from depthsync_flows.export_request import ExportError, find_stitched

    try:  # the finding `depthsync export --video NAME --preset P` does
        path = find_stitched(v, preset=preset)
    except ExportError:
        which = f" of preset {preset!r}" if preset is not None else ""
        raise RunError(f"video {video!r} in store {url!r} has no finished result{which}; run it first "
                       "(api.run or depthsync run)") from None
    return _read(url, v.video_id, path, {})


# ---------------------------------------------------------------------- helpers
def _source(video: Any, name: str | None, K: Any, fps: float | None, scratch: Path, keep: bool) -> str:
    """A path the readers take: ``video`` itself, or an array's frames written losslessly as a
    generic-format folder (under the system's temporary folder, named by the frames' content, when a
    store keeps the result, so that the same frames are the same video of the store)."""
    if not isinstance(video, np.ndarray):
        if K is not None or fps is not None:
            raise RunError("intrinsics= and fps= describe an array's frames; a file or folder brings its own")
        path = os.fspath(video)
        return path if "://" in path else os.path.abspath(path)
    frames = video
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or frames.shape[0] < 1:
        raise RunError(f"video: an array must be RGB frames [T,H,W,3] uint8, got {frames.dtype} "
                       f"{list(frames.shape)}")
    digest = hashlib.sha256(np.ascontiguousarray(frames).tobytes()).hexdigest()[:16]
    root = Path(tempfile.gettempdir()) / "depthsync-frames" / digest if keep else scratch / "frames"
    folder = root / (name or "frames")
    if not (folder / "complete").exists():
        _write_generic(folder, frames, K, fps)
    return str(folder)


def _write_generic(folder: Path, frames: np.ndarray, K: Any, fps: float | None) -> None:
    import cv2

    T, H, W, _ = frames.shape
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    for t in range(T):
        if not cv2.imwrite(str(folder / "rgb" / f"{t:06d}.png"), np.ascontiguousarray(frames[t, :, :, ::-1])):
            raise RunError(f"cannot write frame {t} into {folder}")
    if K is not None:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise RunError(f"intrinsics: expected a [3,3] matrix, got {list(K.shape)}")
        (folder / "intrinsics.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
    if fps is not None:
        if not float(fps) > 0:
            raise RunError(f"fps: expected a positive frame rate, got {fps!r}")
        (folder / "meta.json").write_text(json.dumps({"fps": float(fps)}))
    (folder / "complete").write_text("")


def _options(**given: Any) -> list[str]:
    """The command line's options for the keyword arguments that were given."""
    out: list[str] = []
    flags = {"model": "--model", "tracker": "--tracker", "normals": "--normals", "window": "--window",
             "overlap": "--overlap", "stride": "--stride", "max_frames": "--max-frames"}
    for key, flag in flags.items():
        if given[key] is not None:
            out += [flag, str(given[key])]
    res = given["resolution"]
    if res is not None:
        out += ["--resolution", "x".join(str(int(r)) for r in res) if isinstance(res, (tuple, list)) else str(res)]
    for key, flag in (("model_options", "--model-option"), ("tracker_options", "--tracker-option"),
                      ("normals_options", "--normals-option"), ("config", "--set")):
        for k, value in (given[key] or {}).items():
            out += [flag, f"{k}={_text(value)}"]
    return out


def _text(value: Any) -> str:
    """A value as the command line writes it (``true``, ``0.5``, ``[-2, -1]``, ``lk``)."""
    return value if isinstance(value, str) else json.dumps(value)


def _run_argv(argv: list[str], name: str | None, flow: bool) -> dict[str, Any]:
    from depthsync_flows.cli import build_parser
    from depthsync_flows.cli.common import build_settings, check_input
    from depthsync_flows.video import answer_from_store, input_name, run_video

    args = build_parser().parse_args(argv)
    settings = build_settings(args, "depthsync.zarr")
    check_input(args.input, strict=False, settings=settings)
    source = args.input
    video_name = name or input_name(source)
    found = answer_from_store(source, settings.to_dict())
    if found is not None:
        return found[0]
    if flow:
        from depthsync_flows.video import video_flow  # Prefect only for a video with work left

        return video_flow(source, settings.to_dict(), name=video_name)
    from depthsync_flows.video import input_kind
    from depthsync_storage import DepthStore

    video_id = DepthStore.open(settings.store).claim_video(video_name, source, kind=input_kind(source))
    return run_video(source, settings.to_dict(), video_id, plain=True)


def _read(store_url: str, video_id: str, stitched: str, summary: dict[str, Any]) -> Result:
    from depthsync_flows.cli.run import values_line
    from depthsync_flows.tasks.store import stitch_decoded_path
    from depthsync_storage import DepthStore, layout

    v = DepthStore.open(store_url, mode="r").video(video_id)
    rec = v.record(stitched) or {}
    config = json.loads(rec.get("config_json") or "{}")
    names = set(v.children(stitched))
    metrics = dict(summary.get("metrics") or {})
    if not summary:
        for k in v.children(layout.METRICS):
            mrec = v.record(f"{layout.METRICS}/{k}")
            if mrec is not None and mrec.get("stitched") == stitched:
                metrics = dict(mrec.get("summary") or {})
    metric_depth, units = None, None
    from depthsync_flows.metric_units import pose_far, pose_metric

    pm = pose_metric(v, stitched)
    if pm is not None and "disparity" in names:
        from depthsync_tasks.evaluation.metric_depth import converted_depth

        disp = np.asarray(v.read(f"{stitched}/disparity"), np.float64)
        far = pose_far(v, stitched, pm, float((rec.get("conversion") or {}).get("min_disparity", 0.01)))
        metric_depth, units = converted_depth(disp, pm["scale"], pm["shift"], "disparity", far), pm["said"]
    return Result(
        metric_depth=metric_depth,
        units=units,
        video=video_id,
        preset=str(config.get("preset", "")),
        depth=np.asarray(v.read(f"{stitched}/depth"), dtype=np.float32),
        disparity=np.asarray(v.read(f"{stitched}/disparity"), dtype=np.float32) if "disparity" in names else None,
        intrinsics=np.asarray(v.read(stitch_decoded_path(v, stitched, layout.INTRINSICS)), dtype=np.float64),
        metrics=metrics,
        meaning=values_line(store_url, video_id, stitched),
        store=store_url,
        path=stitched,
        summary={k: val for k, val in summary.items() if k != "internals"},
    )
