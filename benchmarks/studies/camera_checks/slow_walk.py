"""A slow, turning camera for the camera checks (issue 42): the first ``frames`` frames of a synthetic walk
rendered ``slow`` times slower than ``render_walkthrough``'s own pace. The walk's path is laid over
``frames * slow`` frames (so the camera moves ``slow`` times less a frame) while its look-around, pitch and
roll keep their pace in time (``fps``): a camera that creeps and turns, as a hand-held one in a kitchen.
Only the first ``frames`` are rendered. Written as a generic folder (``SyntheticScene.write_folder``)::

    python -m benchmarks.studies.camera_checks.slow_walk --seed 9100005 --frames 300 --slow 5 --out /tmp/slow
"""
from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np


def render_slow_walk(seed: int, frames: int, slow: int, rooms: int = 2, height: int = 96, width: int = 128):
    """``render_walkthrough(seed, frames * slow, rooms)`` with only its first ``frames`` frames rendered."""
    from depthsync_tasks.inputs.synthetic import walkthrough

    if frames < 2 or slow < 1:
        raise ValueError(f"frames must be >= 2 and slow >= 1, got {frames} and {slow}")
    real = walkthrough.render_frames

    def first(world, lights, poses, K, H, W, opt, seed_, flick, moving):
        return real(world, lights, poses[:frames], K, H, W, opt, seed_, flick[:frames], moving)

    walkthrough.render_frames = first
    try:
        scene = walkthrough.render_walkthrough(seed, num_frames=frames * slow, height=height, width=width,
                                               rooms=rooms)
    finally:
        walkthrough.render_frames = real
    return dataclasses.replace(scene, poses=scene.poses[:frames],
                               settings={**scene.settings, "slow": slow, "rendered_frames": frames})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--slow", type=int, default=5)
    p.add_argument("--rooms", type=int, default=2)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    try:
        scene = render_slow_walk(a.seed, a.frames, a.slow, a.rooms)
    except ValueError as exc:
        raise SystemExit(f"slow_walk: {exc}")
    scene.write_folder(a.out)
    P = scene.poses
    step = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    R = np.einsum("tji,tjk->tik", P[:-1, :3, :3], P[1:, :3, :3])
    turn = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    print(json.dumps({"folder": a.out, "median_step_m": float(np.median(step)),
                      "median_turn_deg": float(np.median(turn)), "median_depth_m": float(np.median(scene.depth))}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
