"""Stitching that streams: the windows' latents blended and decoded piece by piece.

:func:`iter_stitched` gives the same video as :func:`stitch_windows`
(DepthCrafter's stitching: latents of consecutive windows blended linearly across each overlap,
the current window's weight rising from 0 to 1, then decoded) without ever holding the whole
video: it reads the windows one after the other, keeps only the frames a later window can still
blend into, and decodes each stretch of frames as soon as no later window touches it.

The decoded pieces, concatenated, are **bit-identical** to ``stitch_windows``' single decode under
this rule, stated for base models in ``BaseDepthModel.decode``: *decode is frame-wise (frame t of
the output depends on latent t only) unless the model states* ``decode_chunk_size`` *, in which
case it decodes consecutive chunks of that many frames starting at frame 0 (a temporal decoder
that mixes the frames of a chunk, as DepthCrafter's and the toy SVD's do).* The pieces are
therefore cut at whole multiples of a *granule* counted from frame 0 (:func:`decode_granule`):

* ``decode_chunk_size`` when the model states it: each piece starts on a chunk boundary and ends
  on one (or at the video's last frame), so the model's own chunking of a piece makes exactly the
  chunks of the whole-video decode;
* else ``batch_size`` when the model states one (a frame-wise model that decodes frames in
  batches, Marigold): the same batches as the whole-video decode, so that even kernels whose
  low-order bits depend on the batch (cuDNN's algorithm choice) give the same bits;
* else 1 (the small model, the identity latent space of regression models).

The latents are decoded in the contiguous layout (as read from the store): a convolutional decoder
may round differently for another memory layout (``channels_last``), so equality with
``stitch_windows`` holds for contiguous latents, which is what the stitch task reads.

Memory: the latents of at most two windows (the window being read and the frames of the previous
ones not yet final, fewer than one window plus one granule) and the values of one piece.
"""
from __future__ import annotations

from typing import Any, Callable, Iterator

import torch

from depthsync_tasks.method.latents import decoder
from depthsync_tasks.method.windows import WindowResult, blend_weights, window_overlaps
from depthsync_tasks.protocols import is_regression


def decode_granule(model: Any) -> int:
    """Frames every decoded piece but the last is a whole multiple of, from frame 0 (see the module)."""
    if is_regression(model):
        return 1  # the identity latent space: values themselves
    for name in ("decode_chunk_size", "batch_size"):
        n = getattr(model, name, None)
        if n is not None:
            if isinstance(n, bool) or int(n) != n or int(n) < 1:
                raise ValueError(f"model {getattr(model, 'name', type(model).__name__)!r}: {name} must be an "
                                 f"int >= 1, got {n!r}")
            return int(n)
    return 1


@torch.no_grad()
def iter_stitched(
    model: Any,
    read_window: Callable[[int], Any],
    windows: list[tuple[int, int]],
    granule: int | None = None,
    skip: int = 0,
) -> Iterator[tuple[int, int, torch.Tensor]]:
    """Blend the windows' latents across each overlap and decode the video in pieces.

    Args:
        model: the base model that produced the windows (its ``decode``; the identity latent space
            for a regression model).
        read_window: ``read_window(i)`` -> window ``i``'s ``WindowResult`` (only ``latents``
            ``[T_i,C,h,w]`` is read) or its latents tensor itself. Called once per window, in order
            ``0, 1, ...``, each window only once the previous pieces were consumed.
        windows: the ``(start, end)`` frame ranges (``windows.plan_windows``), starting at 0,
            contiguous.
        granule: cut pieces at multiples of this many frames (default :func:`decode_granule`);
            another value keeps the rule only for frame-wise decoders.
        skip: frames ``[0, skip)`` are neither decoded nor yielded (a caller that has them already, from
            an earlier stitch of the same first windows); ``skip`` must end a piece.
    Yields:
        ``(start, end, values)``: values ``[end-start,H,W]`` float32 on the CPU, model space;
        consecutive, from 0 to ``windows[-1][1]``; concatenated they equal ``stitch_windows``.
    """
    windows = [(int(s), int(e)) for s, e in windows]
    overlaps = window_overlaps(windows)
    g = decode_granule(model) if granule is None else int(granule)
    if g < 1:
        raise ValueError(f"granule must be >= 1, got {granule}")
    space = decoder(model)
    T = windows[-1][1]
    done = 0  # frames [0, done) are decoded and yielded; tail holds the latents of [done, e_k)
    tail: torch.Tensor | None = None
    for k, ((s, e), o) in enumerate(zip(windows, overlaps)):
        r = read_window(k)
        lat = getattr(r, "latents", r)
        if lat.shape[0] != e - s:
            raise ValueError(f"window {(s, e)} has {e - s} frames but its result has {lat.shape[0]}")
        if tail is None:
            tail = lat.clone(memory_format=torch.contiguous_format)  # [T_0,C,h,w]
        else:
            cur = lat.to(tail).contiguous()  # [T_k,C,h,w]
            if o > 0:  # the same operations as stitch_windows, on the same frames
                wts = blend_weights(o).to(tail).view(o, 1, 1, 1)  # [o,1,1,1] current window's weight
                tail[-o:] = cur[:o] * wts + tail[-o:] * (1 - wts)
            tail = torch.cat([tail, cur[o:]], dim=0)
        del r, lat
        # frames before the next window's start are final; decode whole granules of them
        final = windows[k + 1][0] if k + 1 < len(windows) else T
        end = final if final == T else final // g * g
        if end > done and end <= skip:  # blended as before (later frames need it), not decoded
            tail = tail[end - done:].clone()
            done = end
        elif end > done:
            if done < skip:
                raise ValueError(f"skip {skip} does not end a piece (pieces end at {done} and {end})")
            values = space.decode(tail[: end - done]).detach().float().cpu()  # [end-done,H,W]
            tail = tail[end - done:].clone()
            yield done, end, values
            done = end


def stitch_in_pieces(model: Any, read_window: Callable[[int], Any], windows: list[tuple[int, int]]) -> torch.Tensor:
    """:func:`iter_stitched`'s pieces concatenated: ``[T,H,W]`` (for tests and small videos)."""
    return torch.cat([v for _, _, v in iter_stitched(model, read_window, windows)], dim=0)


@torch.no_grad()
def stitch_windows(
    model: Any, results: list[WindowResult], windows: list[tuple[int, int]]
) -> torch.Tensor:
    """Blend the windows' latents linearly across each overlap and decode the whole video.

    Holds the whole video; :func:`depthsync_tasks.method.stitching.iter_stitched` gives the same
    values in pieces, window by window (what the stitch task uses).

    Args:
        model: the model that produced ``results``.
        results: one :class:`WindowResult` per window, latents ``[T_k,C,h,w]``.
        windows: the ``(start, end)`` frame ranges of ``results`` (``windows.plan_windows``).
    Returns:
        values ``[T,H,W]`` in model space, ``T = windows[-1][1]``, on the CPU.
    """
    if len(results) != len(windows):
        raise ValueError(f"results and windows must have the same length, got {len(results)} and {len(windows)}")
    overlaps = window_overlaps(windows)
    for (s, e), r in zip(windows, results):
        if r.latents.shape[0] != e - s:
            raise ValueError(f"window {(s, e)} has {e - s} frames but its result has {r.latents.shape[0]}")
    latents_all = results[0].latents.clone()  # [T_0,C,h,w]
    for r, o in zip(results[1:], overlaps[1:]):
        cur = r.latents.to(latents_all)  # [T_k,C,h,w]
        if o > 0:
            wts = blend_weights(o).to(latents_all).view(o, 1, 1, 1)  # [o,1,1,1] current window's weight
            latents_all[-o:] = cur[:o] * wts + latents_all[-o:] * (1 - wts)
        latents_all = torch.cat([latents_all, cur[o:]], dim=0)
    return decoder(model).decode(latents_all).detach().float().cpu()  # [T,H,W]
