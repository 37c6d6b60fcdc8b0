"""Plugin calls and plugin output, checked at the door.

Every call of a plugin's component inside a task goes through :func:`call` (or, for the base
model whose methods the sampler calls, :func:`attributed`): an exception raised by the plugin
becomes one :class:`~depthsync_plugins.PluginFailure` whose message is the line the user sees,
``tracker 'X' (package P V) failed on video Y: <message>`` (exit status 3 on the command line).

Every output is checked before the task writes it as complete, so a broken plugin can never leave
a result in the store that later tasks trip over: :func:`tracks`, :func:`normals` and
:func:`window` check shape, dtype, finiteness and value range (pixel coordinates inside the frame
for visible points, unit normals facing the camera); the error names the plugin, its package and
what was expected.

A hung plugin must not hold its video for ever while its lease renews: with
``DEPTHSYNC_PLUGIN_TIMEOUT`` set to a number of seconds, each call (for the base model, each window's
sampling) runs in a watched thread, and when it has not returned after that long the task ends with
the one line ``... failed on video Y: no answer after N s ...`` (exit status 3). Python cannot stop a
thread, so the hung call is abandoned: it keeps running in its daemon thread, holding what it holds,
until the process exits. Unset or ``0``: no limit (the calls run in the task's own thread, as before).
Building a plugin's component (``components.load``) has a limit of its own,
``DEPTHSYNC_PLUGIN_BUILD_TIMEOUT``: a constructor that hangs ends in one line too. Both limits are
``depthsync_flows.watch``'s.
"""
from __future__ import annotations

import contextlib
import contextvars
import threading
from typing import Any, Callable

import numpy as np

from depthsync_flows.components import KIND_LABEL, ComponentSpec
from depthsync_flows.watch import TIMEOUT_ENV, plugin_timeout  # noqa: F401  (re-exported)
from depthsync_flows.watch import thread_state as _thread_state
from depthsync_plugins import PluginError, PluginFailure

#: how far a unit normal's length may be from 1, and a visible point outside the frame (pixels)
UNIT_TOLERANCE = 1e-2
BORDER = 1.0


def _label(spec: ComponentSpec) -> str:
    try:
        package = spec.package()
    except Exception:  # pragma: no cover - the spec was checked before the flow
        package = "?"
    return f"{KIND_LABEL[spec.kind]} {spec.name!r} (package {package})"


def _package(spec: ComponentSpec) -> str:
    try:
        return spec.package()
    except Exception:  # pragma: no cover
        return "?"


def failure(spec: ComponentSpec, video_id: str, message: str) -> PluginFailure:
    """The one-line failure of ``spec`` on ``video_id``."""
    msg = " ".join(str(message).split())
    return PluginFailure(f"{_label(spec)} failed on video {video_id}: {msg}", spec.kind, spec.name, _package(spec),
                         video_id)


def _reason(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def watched(spec: ComponentSpec, video_id: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)`` within :func:`plugin_timeout`: without a limit, in this thread; with
    one, in a daemon thread this one waits for, and a :class:`PluginFailure` when it has not returned
    in time (the call is abandoned, still running). What ``fn`` raises is raised here unchanged."""
    limit = plugin_timeout()
    if limit is None:
        return fn(*args, **kwargs)
    context, state, box = contextvars.copy_context(), _thread_state(), {}

    def work() -> None:
        try:
            with state():
                box["value"] = context.run(fn, *args, **kwargs)
        except BaseException as exc:  # handed to the waiting thread
            box["error"] = exc

    worker = threading.Thread(target=work, name=f"depthsync-plugin-{spec.name}-{video_id}", daemon=True)
    worker.start()
    worker.join(limit)
    if worker.is_alive():
        raise failure(spec, video_id, f"no answer after {limit:g} s ({TIMEOUT_ENV}); the call is abandoned "
                                      f"and this video's task ends")
    if "error" in box:
        raise box["error"]
    return box["value"]


def call(spec: ComponentSpec, video_id: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)``, a method of the plugin's component, within :func:`plugin_timeout`;
    what it raises becomes a :class:`PluginFailure` naming the plugin, its package and the video."""
    try:
        return watched(spec, video_id, fn, *args, **kwargs)
    except PluginFailure:
        raise
    except Exception as exc:
        raise failure(spec, video_id, _reason(exc)) from exc


def _plugin_module_prefix(component: Any) -> str:
    mod = type(component).__module__ or ""
    top = mod.split(".")[0]
    # the built-ins live beside depthsync's own code: only their own modules count as the plugin
    return mod if top in ("depthsync_plugins", "depthsync_tasks", "depthsync_flows") else top


def _raised_in(exc: BaseException, prefix: str) -> bool:
    tb = exc.__traceback__
    while tb is not None:
        name = tb.tb_frame.f_globals.get("__name__", "")
        if name == prefix or name.startswith(prefix + "."):
            return True
        tb = tb.tb_next
    return False


@contextlib.contextmanager
def attributed(spec: ComponentSpec, video_id: str, component: Any):
    """Around code that calls ``component`` among other things (the sampler calls the base
    model): an exception raised inside the component's own code becomes a :class:`PluginFailure`;
    any other exception passes unchanged (it is depthsync's)."""
    prefix = _plugin_module_prefix(component)
    try:
        yield
    except PluginFailure:
        raise
    except Exception as exc:
        if prefix and _raised_in(exc, prefix):
            raise failure(spec, video_id, _reason(exc)) from exc
        raise


def _expect(ok: bool, spec: ComponentSpec, video_id: str, what: str) -> None:
    if not ok:
        raise failure(spec, video_id, what)


def _as_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def tracks(spec: ComponentSpec, video_id: str, tr: Any, rgb_shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """``points`` float32 ``[N,T,2]`` and ``visible`` bool ``[N,T]`` of a tracker's output for a
    window of ``rgb_shape`` ``[T,3,H,W]``, checked: the number of frames T of the window, finite
    coordinates for every point, visible points inside the frame (within one pixel)."""
    T, _, H, W = (int(v) for v in rgb_shape)
    _expect(hasattr(tr, "points") and hasattr(tr, "visible"), spec, video_id,
            f"track() returned {type(tr).__name__}; expected depthsync_tasks.protocols.Tracks(points, visible)")
    points, visible = _as_numpy(tr.points), _as_numpy(tr.visible)
    _expect(points.ndim == 3 and points.shape[1:] == (T, 2), spec, video_id,
            f"track() returned points of shape {tuple(points.shape)}; expected [N, {T}, 2] (N points through the "
            f"window's {T} frames, pixel x, y)")
    _expect(visible.shape == points.shape[:2], spec, video_id,
            f"track() returned visible of shape {tuple(visible.shape)}; expected [N, T] = {tuple(points.shape[:2])}")
    _expect(np.issubdtype(points.dtype, np.floating) or np.issubdtype(points.dtype, np.integer), spec, video_id,
            f"track() returned points of dtype {points.dtype}; expected float32 pixel coordinates")
    _expect(visible.dtype == np.bool_ or np.isin(visible, (0, 1)).all(), spec, video_id,
            f"track() returned visible of dtype {visible.dtype} with values other than 0/1; expected bool")
    points = points.astype(np.float32)
    visible = visible.astype(bool)
    bad = ~np.isfinite(points).all(-1)
    _expect(not bad.any(), spec, video_id,
            f"track() returned {int(bad.sum())} non-finite point coordinates; expected finite (x, y) for every "
            "point and frame (an invisible point holds its nearest known position)")
    vx, vy = points[..., 0][visible], points[..., 1][visible]
    outside = (vx < -BORDER) | (vx > W - 1 + BORDER) | (vy < -BORDER) | (vy > H - 1 + BORDER)
    if outside.any():  # the message indexes the first offender, so it is built only when there is one
        raise failure(spec, video_id,
                      f"track() returned {int(outside.sum())} visible points outside the {W}x{H} frame (e.g. "
                      f"x={float(vx[outside][0]):.1f}, y={float(vy[outside][0]):.1f}); expected pixel coordinates "
                      f"0 <= x <= {W - 1}, 0 <= y <= {H - 1} or visible=False")
    return points, visible


def normals(spec: ComponentSpec, video_id: str, n: Any, shape: tuple[int, int, int]) -> np.ndarray:
    """A normal estimator's output for ``shape`` ``(t, H, W)`` frames as float32 ``[t,3,H,W]``,
    checked: shape, finite, unit length, and facing the camera (z <= 0 for most pixels)."""
    t, H, W = shape
    arr = _as_numpy(n)
    _expect(arr.shape == (t, 3, H, W), spec, video_id,
            f"estimate() returned shape {tuple(arr.shape)}; expected [T,3,H,W] = {(t, 3, H, W)}")
    _expect(np.issubdtype(arr.dtype, np.floating), spec, video_id,
            f"estimate() returned dtype {arr.dtype}; expected float32 unit normals")
    arr = arr.astype(np.float32)
    _expect(bool(np.isfinite(arr).all()), spec, video_id,
            f"estimate() returned {int((~np.isfinite(arr)).sum())} non-finite values; expected finite unit normals")
    length = np.linalg.norm(arr, axis=1)
    worst = float(np.abs(length - 1).max()) if length.size else 0.0
    _expect(worst <= UNIT_TOLERANCE, spec, video_id,
            f"estimate() returned normals of length up to {1 + worst if length.max() > 1 else 1 - worst:.3f}; expected "
            f"unit vectors (length 1 within {UNIT_TOLERANCE})")
    facing = float((arr[:, 2] <= 0).mean()) if arr.size else 1.0
    _expect(facing >= 0.5, spec, video_id,
            f"estimate() returned normals of which only {facing:.0%} face the camera (z <= 0); expected camera axes "
            "x right, y down, z forward with normals pointing toward the camera")
    return arr


def window(spec: ComponentSpec, video_id: str, result: Any, model: Any, rgb_shape: tuple[int, ...]) -> None:
    """A denoised window, checked before it is written: latents ``[T,C,h,w]`` and model-space
    values ``[T,H,W]`` of the window's size, all finite."""
    T, _, H, W = (int(v) for v in rgb_shape)
    C, s = int(model.latent_channels), int(model.latent_scale)
    lat, val = result.latents, result.values
    _expect(tuple(lat.shape) == (T, C, H // s, W // s), spec, video_id,
            f"the window's latents have shape {tuple(lat.shape)}; expected [T,C,h,w] = {(T, C, H // s, W // s)} "
            f"(latent_channels {C}, latent_scale {s})")
    _expect(tuple(val.shape) == (T, H, W), spec, video_id,
            f"decode() gave values of shape {tuple(val.shape)}; expected [T,H,W] = {(T, H, W)}")
    for what, x in (("latents", lat), ("decoded values", val)):
        a = _as_numpy(x)
        _expect(bool(np.isfinite(a).all()), spec, video_id,
                f"the window's {what} hold {int((~np.isfinite(a)).sum())} non-finite values (frames {T}, {H}x{W}); "
                "expected finite model-space values")


def is_plugin_error(exc: BaseException) -> bool:
    """A plugin failed or broke its contract (exit status 3 on the command line)."""
    return isinstance(exc, PluginError)


__all__ = ["TIMEOUT_ENV", "attributed", "call", "failure", "is_plugin_error", "normals",
           "plugin_timeout", "tracks", "watched", "window"]
