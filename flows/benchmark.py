"""The ``benchmark`` flow: presets x video lengths x datasets, cached, with a report.

For each dataset the video is run once per preset at its longest length through the ``video``
flow (every task cached in the store). The shorter lengths are **prefixes**: with windows of
``size`` frames and stride ``size - overlap``, a video of ``L = size + k * stride`` frames is cut
into exactly the first ``k + 1`` windows of the longest run, and every window depends only on its
own frames, the previous window and its seed (``sampler.seed + index``). So the result of an
``L``-frame run is the stitch of those windows, and only the stitch and the evaluation are
computed per length (a test checks the equivalence against a direct ``L``-frame run). A rerun with
one more preset computes only that preset; a rerun with nothing new recomputes nothing.

The report (``depthsync_flows.report``) is written to ``--out``: the paper's Tables 1, 3 and 6 as
markdown, metric against length, per-window scale against window index, a time slice like the
paper's Fig. 4, and absolute-error maps.
"""
from __future__ import annotations

import os
import re
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from prefect import flow

from depthsync_flows import prefect_params

prefect_params.install()  # the benchmark flow's recorded parameters: credentials masked

#: the presets of the paper's comparison (issue: Tables 1 and 3)
DEFAULT_PRESETS = ["baseline", "lite", "scale", "geometry", "paper", "post-both"]
#: the paper's Table 1 lengths for 90-frame windows with overlap 30 (2 to 7 windows)
DEFAULT_LENGTHS = [150, 210, 270, 330, 390, 450]


@dataclass
class Dataset:
    name: str
    path: str
    max_frames: int


class PeakRSS:
    """Peak resident memory of this process (MB) while the block runs, sampled every 50 ms."""

    def __init__(self) -> None:
        self.peak = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def rss_mb() -> float:
        try:
            with open("/proc/self/status") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        return float(line.split()[1]) / 1024.0
        except OSError:
            pass
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self.rss_mb())
            self._stop.wait(0.05)

    def __enter__(self) -> "PeakRSS":
        self.peak = self.rss_mb()
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.rss_mb())


def prefix_lengths(lengths: list[int], num_frames: int, size: int, overlap: int) -> list[int]:
    """The lengths that can be answered from the windows of a ``num_frames`` run: ``num_frames``
    itself and every ``L < num_frames`` of the form ``size + k * (size - overlap)``.

    Raises ``ValueError`` naming a length that is not of that form."""
    stride = size - overlap
    out = []
    for L in sorted(set(int(x) for x in lengths)):
        if L > num_frames:
            continue
        if L != num_frames and (L < size or (L - size) % stride):
            raise ValueError(
                f"--lengths: {L} frames is not a prefix of the windows (expected {size} + k*{stride}, "
                f"e.g. {', '.join(str(size + k * stride) for k in range(1, 5))}, or the full length)"
            )
        out.append(L)
    if num_frames not in out:
        out.append(num_frames)
    return out


def cell_entry(metrics: dict[str, Any], windows: int) -> dict[str, Any]:
    """The numbers of one (preset, length) cell from the evaluate task's metrics."""
    depth = metrics.get("depth", {})
    pw = depth.get("per_window") or {}
    video = metrics.get("video", {})
    cons = metrics.get("consistency", {})
    g = depth.get("scale")
    scales = pw.get("scales") or []
    rel_scales = [(s / g) if (s is not None and g) else None for s in scales]

    def num(d: dict[str, Any], k: str) -> float | None:
        v = (d or {}).get(k)
        return float(v) if isinstance(v, (int, float)) else None

    return {
        "windows": windows,
        "abs_rel": num(depth, "abs_rel"),
        "delta1": num(depth, "delta1"),
        "abs_rel_pw": num(pw, "abs_rel"),
        "delta1_pw": num(pw, "delta1"),
        "mfc": num(video.get("mfc", {}), "mfc"),
        "frame_scale_spread": num(cons, "frame_scale_spread"),
        "disparity_corr": num(cons, "disparity_corr"),
        "ate": num(video.get("ate", {}), "ate"),
        "rpe_trans": num(video.get("rpe", {}), "rpe_trans"),
        "rpe_rot": num(video.get("rpe", {}), "rpe_rot_deg"),
        "window_scales": rel_scales,
    }


def _visuals(store_url: str, video_id: str, stitched: dict[str, str], frames_ref: dict[str, Any],
             frame: int | None = None) -> dict[str, Any]:
    """Image column over time and one frame's error maps, from the stored results."""
    from depthsync_storage import DepthStore, layout

    from depthsync_tasks.evaluation import alignment as M
    from depthsync_flows import tasks

    v = DepthStore.open(store_url).video(video_id)
    rgb = v.read(tasks.decoded_path(frames_ref, layout.FRAMES))  # [T,H,W,3] uint8
    gt = v.read(tasks.decoded_path(frames_ref, layout.GT_DEPTH))  # [T,H,W]
    T, H, W = gt.shape
    col = W // 2
    frame = T // 2 if frame is None else frame
    out: dict[str, Any] = {"column": col, "frame": frame, "rgb_slice": rgb[:, :, col].transpose(1, 0, 2),
                           "gt_slice": gt[:, :, col].T, "rgb_frame": rgb[frame], "pred_slices": {}, "error_maps": {}}
    for preset, (path, space) in stitched.items():
        pred = v.read(f"{path}/{space}")
        aligned, _ = M.align_disparity_global(pred, gt, None, space, None)
        aligned = np.asarray(aligned, np.float32)
        out["pred_slices"][preset] = aligned[:, :, col].T
        g = gt[frame]
        err = np.where(g > 0, np.abs(aligned[frame] - g) / np.where(g > 0, g, 1), np.nan)
        out["error_maps"][preset] = err
    return out


def run_benchmark(
    datasets: list[Dataset],
    configs: dict[str, dict[str, Any]],
    lengths: list[int],
    settings: dict[str, Any],
    log=None,
    preset_settings: dict[str, dict[str, Any]] | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The benchmark's body (inside a flow run). ``configs``: preset name -> its effective
    configuration (``Config.to_dict()``, overrides applied); ``settings``: the run settings of the
    CLI (store, model, tracker, normals, resolution); ``preset_settings``: preset name -> the run
    settings it runs with instead (a preset's own tracker and track resolution,
    ``PRESET_RUN_SETTINGS``). Returns ``(results, visuals)``."""
    from depthsync_flows import tasks
    from depthsync_flows.settings import RunSettings
    from depthsync_flows.video import run_video

    from depthsync_tasks.method.config import Config
    from depthsync_tasks.method.windows import plan_windows

    log = log or tasks.log()
    results: dict[str, Any] = {"datasets": {}}
    visuals: dict[str, Any] = {}
    for ds in datasets:
        d: dict[str, Any] = {"path": ds.path, "presets": {}}
        stitched_full: dict[str, tuple[str, str]] = {}
        video_id = None
        for preset, cfg_dict in configs.items():
            cfg = Config.from_dict(cfg_dict)
            own = (preset_settings or {}).get(preset, {})
            s = RunSettings.from_dict({**settings, **own, "config": cfg.to_dict(), "max_frames": ds.max_frames})
            log.info("benchmark: %s, preset %s, up to %d frames", ds.name, preset, ds.max_frames)
            t0 = time.perf_counter()
            with PeakRSS() as mem:
                res = run_video(ds.path, s.to_dict())
            wall = time.perf_counter() - t0
            video_id = res["video"]
            d["resolution"] = list(res["resolution"])  # what the processing resolution resolved to
            T = res["frames"]
            size, overlap = cfg.window.size, cfg.window.overlap
            full = [tuple(w) for w in res["internals"]["windows"]]
            lens = prefix_lengths(lengths, T, size, overlap)
            d["lengths"] = lens
            timing_sum: dict[str, float] = {}
            for tm in res["timings"]:
                for k, val in (tm or {}).items():
                    timing_sum[k] = timing_sum.get(k, 0.0) + float(val)
            entry: dict[str, Any] = {
                "lengths": {},
                "cost": {"frames": T, "windows": len(full), "wall_s": wall if res["computed"] else None,
                         "windows_s": timing_sum.get("total"), "timing": timing_sum,
                         "peak_rss_mb": mem.peak if res["computed"] else None,
                         "cached": not res["computed"]},
                "config_hash": cfg.window_hash(),
            }
            if own:
                entry["run_settings"] = {k: own[k] for k in sorted(own)}
            if not res["computed"]:
                # wall time of a cached run says nothing: keep the stored per-window timings only
                entry["cost"]["note"] = "all windows cached in this run: wall time and memory not measured"
            stitched_full[preset] = (res["stitched"], res["internals"]["space"])
            frames_ref = res["internals"]["frames_ref"]
            for L in lens:
                wl = plan_windows(L, size, overlap)
                n = len(wl)
                if [tuple(w) for w in wl] != full[:n]:
                    raise RuntimeError(f"windows of {L} frames are not a prefix of the {T}-frame run: "
                                       f"{wl} vs {full[:n]}")
                if L == T:
                    metrics = res["internals"]["metrics_raw"]
                else:
                    st = tasks.stitch(s.to_dict(), video_id, res["internals"]["windows_set"], [list(w) for w in wl],
                                      res["internals"]["window_keys"][n - 1], frames_ref)
                    ev = tasks.evaluate(s.to_dict(), video_id, frames_ref, st, [list(w) for w in wl],
                                        res["internals"]["tracks_refs"][:n])
                    metrics = ev["metrics"]
                entry["lengths"][str(L)] = cell_entry(metrics, n)
            d["presets"][preset] = entry
        if video_id is not None and stitched_full:
            try:
                visuals[ds.name] = _visuals(settings["store"], video_id, stitched_full, frames_ref)
            except Exception as exc:  # pictures are a courtesy; the tables stand without them
                log.warning("benchmark: no pictures for %s: %s", ds.name, exc)
        results["datasets"][ds.name] = d
    return results, visuals


@flow(name="benchmark", validate_parameters=False)
def benchmark_flow(datasets: list[dict[str, Any]], configs: dict[str, dict[str, Any]], lengths: list[int],
                   settings: dict[str, Any], preset_settings: dict[str, dict[str, Any]] | None = None,
                   ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Presets x lengths x datasets into the store; returns (results, visuals)."""
    return run_benchmark([Dataset(**d) for d in datasets], configs, lengths, settings, preset_settings=preset_settings)


def default_datasets(root: str | None = None) -> list[Dataset]:
    """The real sequences beside the checkout: 7-Scenes RedKitchen (600 frames) and TUM fr1_rpy
    (300 frames)."""
    from depthsync_tasks.inputs.shared_data import data_root_candidates, find_data_root

    root = root or str(find_data_root() or data_root_candidates()[0])
    return [Dataset("7scenes_redkitchen", os.path.normpath(os.path.join(root, "7scenes_redkitchen")), 600),
            Dataset("tum_fr1_rpy", os.path.normpath(os.path.join(root, "tum_fr1_rpy")), 300)]


#: the built-in synthetic walkthrough: ``synthetic-walk=SEED:FRAMES[:ROOMS][@HxW]``
SYNTHETIC_WALK = "synthetic-walk"
#: its rendering resolution: the default model's processing resolution, so ground truth is exact there
WALK_SIZE = (96, 128)


def walk_rooms(frames: int) -> int:
    """Rooms of a walkthrough of ``frames`` frames when not given: one per about 250 frames, 2 to 8."""
    return int(min(8, max(2, round(frames / 250))))


def synthetic_walk_folder(seed: int, frames: int, rooms: int, root: str, size: tuple[int, int] = WALK_SIZE) -> str:
    """Render ``render_walkthrough(seed, frames, rooms=rooms)`` at ``size`` (default ``WALK_SIZE``;
    a larger one is a source resolution above the processing one, as a camera's) once into a generic
    folder under ``root`` and return it. A folder counts as rendered only with its completion marker,
    which is written into the private temporary folder before that folder is renamed into place in
    one step, so an interrupted render is redone, never half-used; a rendered one is reused as it is
    (same seed, same bytes, same cache keys). Two runs rendering the same walk at once (two benchmark
    processes sharing ``root``) do not disturb each other: whoever renames second finds the first
    one's complete folder, keeps it and drops its own."""
    import json
    import shutil

    size = (int(size[0]), int(size[1]))
    name = f"walk_s{seed}_f{frames}_r{rooms}_{size[0]}x{size[1]}"
    path = os.path.join(root, name)
    marker = os.path.join(path, ".complete")
    if os.path.exists(marker):
        return path
    from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough

    tmp = f"{path}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    scene = render_walkthrough(seed, num_frames=frames, height=size[0], width=size[1], rooms=rooms)
    scene.write_folder(tmp)
    with open(os.path.join(tmp, ".complete"), "w") as fh:
        json.dump({"seed": seed, "frames": frames, "rooms": rooms, "size": list(size)}, fh)
    os.makedirs(root, exist_ok=True)
    try:
        os.rename(tmp, path)  # fails while ``path`` exists
    except OSError:
        if os.path.exists(marker):  # another run finished the same render first: use it
            shutil.rmtree(tmp, ignore_errors=True)
            return path
        shutil.rmtree(path, ignore_errors=True)  # a folder left by an interrupted render
        os.rename(tmp, path)
    return path


def parse_dataset(text: str, synthetic_root: str | None = None, render: bool = True) -> Dataset:
    """``NAME=PATH[:MAX_FRAMES]``, or ``synthetic-walk=SEED:FRAMES[:ROOMS][@HxW]``: a walkthrough rendered
    (once, see :func:`synthetic_walk_folder`) at ``HxW`` (default ``WALK_SIZE``) into ``synthetic_root``
    (default ``./synthetic``); one rendered at another size is named ``synthetic_walk_SEED_HxW``.
    ``render=False`` checks the text only and leaves a walkthrough's ``path`` empty (the command line
    checks every argument against it before it spends minutes rendering)."""
    if text.startswith(SYNTHETIC_WALK + "="):
        spec, at, size_text = text.split("=", 1)[1].partition("@")
        parts = spec.split(":")
        if not (2 <= len(parts) <= 3 and all(p.strip().isdigit() for p in parts)):
            raise ValueError(f"--dataset {text!r}: expected {SYNTHETIC_WALK}=SEED:FRAMES or "
                             f"{SYNTHETIC_WALK}=SEED:FRAMES:ROOMS (optionally @HxW)")
        size = WALK_SIZE
        if at:
            m = re.fullmatch(r"(\d+)[xX](\d+)", size_text.strip())
            if not m or int(m.group(1)) < 8 or int(m.group(2)) < 8:
                raise ValueError(f"--dataset {text!r}: expected @HxW after the walkthrough (e.g. @384x512), both >= 8")
            size = (int(m.group(1)), int(m.group(2)))
        seed, frames = int(parts[0]), int(parts[1])
        rooms = int(parts[2]) if len(parts) == 3 else walk_rooms(frames)
        if frames < 2 or rooms < 1:
            raise ValueError(f"--dataset {text!r}: FRAMES must be >= 2 and ROOMS >= 1")
        name = f"synthetic_walk_{seed}" if size == WALK_SIZE else f"synthetic_walk_{seed}_{size[0]}x{size[1]}"
        if not render:
            return Dataset(name, "", frames)
        root = synthetic_root or os.path.abspath("synthetic")
        return Dataset(name, synthetic_walk_folder(seed, frames, rooms, root, size), frames)
    if "=" not in text:
        raise ValueError(f"--dataset {text!r}: expected NAME=PATH or NAME=PATH:MAX_FRAMES")
    name, rest = text.split("=", 1)
    path, _, mx = rest.rpartition(":") if rest.rpartition(":")[2].isdigit() else (rest, "", "")
    if not os.path.exists(path):
        raise ValueError(f"--dataset {text!r}: no such path {path!r}")
    return Dataset(name.strip(), os.path.abspath(path), int(mx) if mx else 10**9)


def findings_for(results: dict[str, Any]) -> list[str]:
    from depthsync_flows.report import findings

    out = []
    for ds, d in results["datasets"].items():
        out += findings(results, ds, max(d["lengths"]))
    return out
