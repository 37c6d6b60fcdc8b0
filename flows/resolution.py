"""The processing resolution of a run: what a ``--resolution`` request (or none) becomes for an
input and a base model (:func:`resolve_resolution`, the decode task's rule), and, before anything
runs, that size with a base model and the memory one window at it needs (:func:`resolution_plan`).
"""
from __future__ import annotations

import os
from typing import Any

from depthsync_flows.components import ComponentSpec, load

#: with no ``--resolution``: an input wider than the model's default aspect ratio by more than this
#: factor (the small model's training crops jitter the aspect by e^0.1) keeps its own aspect ratio at the
#: default height, so a 16:9 video is processed at 96x176 rather than squeezed into 96x128; narrower inputs
#: (portrait) take the default (measured: docs/measurements.md, "The input's aspect ratio")
WIDE_INPUT_FACTOR = 1.1


def resolve_resolution(
    request: list[int | None] | None,
    native: tuple[int, int] | None,
    default: tuple[int, int],
    multiple: int,
) -> tuple[int, int]:
    """Processing ``(H, W)``: the request (``[H, W]`` or ``[None, W]`` keeping the input's aspect
    ratio) or else the model's ``default``, except that an input (``native``, its ``(H, W)``; None when
    unknown) wider than the default's aspect ratio by more than :data:`WIDE_INPUT_FACTOR` keeps its
    aspect ratio at the default height; each side rounded to the nearest ``multiple`` (at least one
    multiple)."""

    def rnd(v: float) -> int:
        return max(multiple, int(v / multiple + 0.5) * multiple)  # halves round up

    if request is None:
        h0, w0 = default
        if native is not None and native[1] * h0 > WIDE_INPUT_FACTOR * w0 * native[0]:
            return rnd(h0), rnd(h0 * native[1] / native[0])
        return rnd(h0), rnd(w0)
    h, w = request
    if h is None:
        if native is None:
            raise ValueError("a [None, W] resolution request needs the input's size")
        h = native[0] * w / native[1]
    return rnd(h), rnd(w)


#: a rough upper bound of the memory a base model needs per pixel of a window frame (activations,
#: latents, guidance buffers); a model may state its own as ``memory_bytes_per_pixel``
DEFAULT_BYTES_PER_PIXEL = 256


def resolution_plan(spec: ComponentSpec, request: list[int | None] | None, window: int,
                    native: tuple[int, int] | None = None) -> dict[str, Any]:
    """What a ``--resolution`` request (None: none) becomes with this base model, before anything runs:
    ``{"hw": [H or None, W], "rounded": bool, "multiple": m, "need_bytes": n, "default": [H, W]}``
    (``default``: the model's default resolution, the one it was trained at), each side rounded
    to the model's ``resolution_multiple`` as the decode task does, and the estimated memory of
    one window at that size. With the input's ``native`` ``(H, W)`` the size is the decode task's
    exactly (:func:`resolve_resolution`: no request keeps a wide input's aspect ratio, a width
    takes the input's); without it a width alone is estimated as a square frame."""
    model = load(spec)
    multiple = int(model.resolution_multiple)
    default = tuple(model.default_resolution)
    per_pixel = int(getattr(model, "memory_bytes_per_pixel", DEFAULT_BYTES_PER_PIXEL))
    if native is not None:
        got = list(resolve_resolution(request, tuple(int(v) for v in native), default, multiple))
        return {"hw": got, "rounded": request is not None and got != list(request), "multiple": multiple,
                "need_bytes": int(window) * got[0] * got[1] * per_pixel, "default": list(default)}
    if request is None:
        request = list(default)
    h, w = request
    if h is None:
        rw = resolve_resolution([w, w], (w, w), tuple(model.default_resolution), multiple)[1]
        hw, est_h = [None, rw], rw
    else:
        hw = list(resolve_resolution([h, w], (h, w), tuple(model.default_resolution), multiple))
        est_h = hw[0]
    need = int(window) * int(est_h) * int(hw[1]) * per_pixel
    return {"hw": hw, "rounded": hw != list(request), "multiple": multiple, "need_bytes": need,
            "default": list(model.default_resolution)}


def available_memory() -> int:
    """Bytes of memory available to a run now."""
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except Exception:  # pragma: no cover - psutil missing
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
