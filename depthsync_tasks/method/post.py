"""Post-processing of a denoised window (``config.post``, the paper's Table 3 comparison, and the
``known-cameras`` preset's anchoring): applied to the decoded window after the last denoising step.
"""
from __future__ import annotations

import time
from typing import Any

import torch

from depthsync_tasks.method import guidance

__all__ = ["post_process"]


def post_process(vae, model, latents, config, window, prev, prev_values, timing, report=None):
    """Step 6 of :func:`~depthsync_tasks.method.sampler.denoise_window`: ``post.anchor`` /
    ``post.scale`` / ``post.geometry`` on the decoded window (decoded once for all), re-encoded to
    latents; returns ``(latents [T,C,h,w], info)``.

    ``window`` is the window's :class:`~depthsync_tasks.method.windows.WindowInputs` as the sampler
    prepared them (on the device, intrinsics filled in when post geometry needs them); ``prev`` the
    previous window's result and ``prev_values`` ``[o,H,W]`` its last ``o`` values (None for a
    first window); ``timing`` the window's timing, added to.
    """
    rgb, K, tracks, normals, poses = window.rgb, window.intrinsics, window.tracks, window.normals, window.poses
    o = window.overlap if prev is not None else 0
    post_info: dict[str, Any] = {}
    if config.post.anchor or config.post.scale or config.post.geometry:
        t0, vae0 = time.perf_counter(), timing["vae"]
        from depthsync_tasks.geometry.alignment import fit_scale_shift
        from depthsync_tasks.method.anchoring import anchor_window

        values = vae.decode(latents)  # [T,H,W], decoded once for every post step
        from depthsync_tasks.method.config import learning_rate

        lr = learning_rate(config.geometry.lr, -1, "geometry")

        def geometry(v: torch.Tensor, known: Any = None) -> tuple[torch.Tensor, dict[str, Any]]:
            with torch.enable_grad():
                out, ginfo = guidance.optimize_values(
                    v, model.output_space, rgb, K, tracks, normals, config.geometry, lr, config.post.geometry_iters,
                    progress=report.iterations("post", 0) if report is not None else None, poses=known,
                )
            return out, {"lr": lr, **ginfo}

        if config.post.anchor:
            # post.geometry with post.anchor runs on the anchored depth, in the poses' units (and with the
            # poses themselves under geometry.poses="input"), before the window is mapped into the model's range
            # (under post.anchor_cameras = "tracks" the poses are the odometry's, handed to refine by the anchoring)
            known = poses if config.geometry.poses == "input" else None

            def refine(v: torch.Tensor, cameras: Any = None) -> tuple[torch.Tensor, dict[str, Any]]:
                if config.post.anchor_cameras == "tracks":
                    return geometry(v, cameras if config.geometry.poses == "input" else None)
                return geometry(v, known)

            values, post_info["anchor"] = anchor_window(values, model.output_space, tracks, K, poses, config.post, prev,
                                                        refine=refine if config.post.geometry else None, overlap=o)
        if config.post.scale and o > 0:
            s, t = fit_scale_shift(values[:o], prev_values, method=config.scale.fit)
            values = float(s) * values + float(t)  # [T,H,W] applied to the whole window
            post_info["scale"] = {"scale": float(s), "shift": float(t)}
        if config.post.geometry and not config.post.anchor:
            values, post_info["geometry"] = geometry(values)
        if post_info:
            latents = vae.encode(values).to(latents)  # [T,C,h,w] re-encoded
        timing["post"] += time.perf_counter() - t0 - (timing["vae"] - vae0)
    return latents, post_info
