"""Geometry-guidance losses (the paper's supplement, "Loss Terms in Geometry Guidance") and the
depth optimisation that geometry guidance runs on a decoded window.

All losses act on z-depth ``[T,H,W]`` (not disparity: the caller converts with
``alignment.depth_from_disparity`` / ``disparity_from_depth``) and are differentiable.

* ``reprojection_loss``  ``L_d``: L1 between ``d_i`` and ``d_{j->i}`` over ordered pairs
  ``0 < |i-j| <= max_gap`` (both directions), mean over each pair's valid pixels, then mean over
  pairs. ``d_{j->i}`` is ``d_j`` at the pixel where ``d_i`` projects into ``j``, lifted to 3D and
  expressed as a z-depth in camera ``i`` (``geometry.warp_depth``).
* ``tracking_loss``      ``L_t``: Euclidean distance between the 3D point of a track in frame ``i``
  and its point in frame ``i+1`` moved into camera ``i``; adjacent pairs only; mean over the
  pair's tracks visible in both frames, then mean over pairs.
* ``normal_loss``        ``L_n``: mean of ``1 - cos(n_pre, n(depth))``.
* ``smoothness_loss``    ``L_s``: ``mean |dx d| exp(-|dx I|) + mean |dy d| exp(-|dy I|)``.

Speed (``optimize_depth`` runs 80 iterations per guided step on windows of ~90 frames): every
term is evaluated by a *plan* that holds what does not depend on the depth (pair homographies,
pixel rays, validity of the normal estimates, image-gradient weights, track sample positions),
built once per :func:`optimize_depth` call. The reprojection, normal and smoothness plans compute
the loss and its gradient together in one pass over cache-sized chunks (pairs x pixel rows,
frames), with the gradient written out by hand (``_FusedLoss``); on CPU the reprojection and
normal terms run as single C loops (``_kernels``, compiled on first use; the torch code
is the fallback without a C compiler or off the CPU, ``DEPTHSYNC_NO_C_KERNELS=1`` forces it). The
values and gradients are those of the straightforward autograd formulation through
``geometry.warp_depth`` / ``geometry.normals_from_depth`` (``tests/test_losses_reference.py``
checks every backend against it in float64). Memory stays bounded by the chunk size
(``_common._CHUNK_ELEMENTS``) plus a few ``[T,H,W]`` buffers, whatever the number of pairs.

Depth positivity in :func:`optimize_depth`: the optimised variable is depth itself (as the paper
says: AdamW on the decoded depth); after every step it is clamped to ``min_depth`` (default
``0.1 * min(input depth)``).
"""
from __future__ import annotations

from depthsync_tasks.method.losses._common import pair_list  # noqa: F401  (tests build pair lists with it)
from depthsync_tasks.method.losses.normal import normal_loss
from depthsync_tasks.method.losses.objective import geometry_loss, optimize_depth
from depthsync_tasks.method.losses.reprojection import reprojection_loss
from depthsync_tasks.method.losses.smoothness import smoothness_loss
from depthsync_tasks.method.losses.tracking import tracking_loss

__all__ = [
    "reprojection_loss",
    "tracking_loss",
    "normal_loss",
    "smoothness_loss",
    "geometry_loss",
    "optimize_depth",
]
