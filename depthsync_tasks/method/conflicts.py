"""Which configuration keys contradict each other: :func:`config_conflict` names the first such
pair of a :class:`~depthsync_tasks.method.config.Config`, so that the command line and the window
task refuse it before any step runs."""
from __future__ import annotations

from depthsync_tasks.method.config import Config

__all__ = ["config_conflict"]


def config_conflict(cfg: Config) -> str | None:
    """The one-line reason ``cfg``'s keys contradict each other, or None.

    ``geometry.poses = "input"`` makes the geometry losses use the input's camera poses, which only
    holds for depth in the poses' units: the anchored depth of ``post.anchor``, optimised by
    ``post.geometry``. In-loop geometry guidance works on the model's affine-invariant depth, in no
    camera's units, so it refuses them. ``geometry.refine_iters`` refines a coarse-grid result, so it
    needs ``geometry.resolution_factor > 1``; without it the iterations would silently not run.
    """
    if cfg.geometry.refine_iters > 0 and cfg.geometry.resolution_factor <= 1:
        return (f"geometry.refine_iters={cfg.geometry.refine_iters} refines the coarse-grid optimisation and needs "
                f"geometry.resolution_factor > 1 (got {cfg.geometry.resolution_factor}); for more full-resolution "
                "iterations set geometry.iters instead")
    if cfg.post.anchor_cameras == "tracks" and not cfg.post.anchor:
        return ("post.anchor_cameras='tracks' chooses the anchoring's cameras and needs post.anchor=true "
                "(as in --preset known-cameras --set post.anchor_cameras=tracks)")
    if cfg.post.anchor_bridge and not cfg.post.anchor:
        return ("post.anchor_bridge=true fits the windows the anchoring leaves as predicted to the previous one and "
                "needs post.anchor=true (as in --preset tracked-cameras)")
    if cfg.stitch.scale_fusion > 0 and not (cfg.post.anchor and cfg.post.anchor_cameras == "tracks"):
        return (f"stitch.scale_fusion={cfg.stitch.scale_fusion:g} fuses the scales of windows anchored to cameras from "
                "the tracks with the model's and needs post.anchor=true and post.anchor_cameras='tracks' (as in "
                "--preset tracked-cameras); with the input's poses the chain does not wander")
    if cfg.post.anchor_chain != "cameras" and cfg.post.anchor_cameras != "tracks":
        return (f"post.anchor_chain={cfg.post.anchor_chain!r} chains the odometry's windows and needs "
                f"post.anchor_cameras='tracks' (got {cfg.post.anchor_cameras!r})")
    if cfg.geometry.poses != "input":
        return None
    if cfg.geometry.enabled:
        return ("geometry.poses='input' applies only to the post geometry of anchored depth (post.anchor and "
                "post.geometry, as the known-cameras preset sets them); in-loop geometry guidance "
                "(geometry.enabled) optimises the model's affine-invariant depth, which is not in the poses' units: "
                "set geometry.enabled=false or geometry.poses=pnp")
    if not (cfg.post.anchor and cfg.post.geometry):
        return ("geometry.poses='input' needs post.anchor=true and post.geometry=true (the post geometry of the "
                f"anchored depth); got post.anchor={str(cfg.post.anchor).lower()}, "
                f"post.geometry={str(cfg.post.geometry).lower()}")
    return None
