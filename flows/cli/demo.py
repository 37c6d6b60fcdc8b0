"""``depthsync demo``: render a synthetic video, run it, write a depth video and print metrics."""
from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

from depthsync_flows.cli.common import add_run_options, build_settings, parse_int, print_json
from depthsync_flows.cli.run import run_one, video_report

#: the demo's defaults; they differ from the paper preset's 90-frame windows so that the demo's
#: short synthetic video spans several windows on a CPU in well under 3 minutes
DEMO_DEFAULTS = {"frames": 64, "resolution": "96x128", "window": 16, "overlap": 4, "seed": 3}


def add_parser(sub: Any) -> None:
    p = sub.add_parser("demo", help="render a synthetic video, run it, write a depth video and print metrics")
    add_run_options(p)
    p.add_argument("--out", default="depthsync-demo", help="folder for the rendered input and the depth video")
    p.add_argument("--frames", type=str, default=str(DEMO_DEFAULTS["frames"]), help="frames of the synthetic video")
    p.add_argument("--seed", type=str, default=str(DEMO_DEFAULTS["seed"]), help="synthetic scene seed")


def render_demo_input(out: str, frames: int, seed: int, log) -> str:
    """The synthetic demo video as a folder with ground truth, rendered once (a marker written last)."""
    from depthsync_tasks.inputs.synthetic import render_scene

    folder = os.path.join(out, f"input-seed{seed}-{frames}f")
    marker = os.path.join(folder, ".complete")
    if os.path.exists(marker):
        log(f"render: cached {folder}")
        return folder
    t0 = time.perf_counter()
    scene = render_scene(seed=seed, num_frames=frames, height=96, width=128)
    scene.write_folder(folder)
    with open(marker, "w") as f:
        f.write("ok\n")
    log(f"render: {frames} frames of synthetic scene {seed} in {time.perf_counter() - t0:.1f}s -> {folder}")
    return folder


def command(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    if args.resolution is None:
        args.resolution = DEMO_DEFAULTS["resolution"]
    if args.window is None:
        args.window = str(DEMO_DEFAULTS["window"])
    if args.overlap is None:
        args.overlap = str(DEMO_DEFAULTS["overlap"])
    frames = parse_int(args.frames, "--frames", minimum=2)
    seed = parse_int(args.seed, "--seed", minimum=0)
    # at the demo's small windows the paper's learning rates (tied to its 90x4x56x80 latents)
    # diverge: keep the paper's per-iteration contraction instead
    settings = build_settings(args, os.path.join(out, "store.zarr"), {"scale.lr_mode": "contraction"})
    log = (lambda msg: print(msg, file=sys.stderr)) if args.json else print
    cfg = settings.method()
    log(f"demo: window {cfg.window.size}, overlap {cfg.window.overlap} at {args.resolution} (the paper preset uses "
        f"90/25 at full resolution; the demo's short video needs shorter windows to span several), "
        f"scale.lr_mode={cfg.scale.lr_mode}")
    source = render_demo_input(out, frames, seed, log)
    result = run_one(source, settings.to_dict(), "demo", args.always_flow)
    video_path = write_depth_video(settings.store, result, os.path.join(out, "depth.mp4"))
    result["depth_video"] = video_path
    result["total_seconds"] = round(time.perf_counter() - t0, 3)
    if args.json:
        print_json(result)
    else:
        print(video_report(result))
        print(f"  depth video: {video_path}")
        print(f"demo finished in {result['total_seconds']:.1f}s")
    return 0


def write_depth_video(store_url: str, result: dict[str, Any], path: str) -> str:
    """RGB and colour-mapped stitched disparity side by side as an mp4."""
    from depthsync_storage import DepthStore

    from depthsync_tasks.outputs import visualize

    from depthsync_flows.tasks import decoded_path

    v = DepthStore.open(store_url, mode="r").video(result["video"])
    decode = v.read_attrs(result["stitched"]).get("decode")
    rgb = v.read(decoded_path(decode, "frames"))
    names = v.children(result["stitched"])
    values = v.read(f"{result['stitched']}/{'disparity' if 'disparity' in names else 'depth'}")
    colour = visualize.colorize(values, invert="disparity" not in names)
    fps = float(v.read_attrs(decoded_path(decode, "frames")).get("ref", {}).get("fps") or 10.0) or 10.0
    return str(visualize.write_video(visualize.side_by_side(rgb, colour), path, fps=fps))
