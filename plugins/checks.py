"""The protocol check of a built component (``check_component``): every member its protocol names,
the allowed values of ``output_space`` and ``invariance``, the latent geometry, and for base models a
tiny encode -> condition -> denoise -> decode round trip. Messages name the attribute, the plugin,
its package and what was expected.
"""
from __future__ import annotations

import math
from typing import Any

from depthsync_plugins.entries import KIND_LABEL, KINDS, Entry, PluginError, log_warning, one_line


def _protocol_members(protocol: type) -> list[str]:
    names = set(getattr(protocol, "__annotations__", {}))
    names |= {n for n, v in vars(protocol).items() if callable(v) and not n.startswith("_")}
    return sorted(names)



def _is_pos_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v > 0



def check_component(entry: Entry, obj: Any, options: dict[str, Any] | None = None) -> None:
    """Check a built component against its kind's protocol; :class:`PluginError` naming the
    attribute, the plugin, its package and what was expected. A ``.version`` that disagrees with
    the registration's (what cache keys use) is a warning."""
    kind = entry.kind
    protocol = KINDS[kind][1]
    from depthsync_tasks.protocols import RegressionDepthModel, is_regression

    regression = kind == "model" and is_regression(obj)  # the other kind of base model (no schedule)
    if regression:
        protocol = RegressionDepthModel
    where = f"{KIND_LABEL[kind]} {entry.name!r} from plugin {entry.plugin_name!r} (package {entry.package})"

    def fail(attr: str, expected: str, got: Any = None, show: bool = True) -> None:
        got_s = f", got {got!r}" if show else ""
        raise PluginError(f"{where} does not satisfy {protocol.__name__}: {attr}: expected {expected}{got_s}")

    missing = [m for m in _protocol_members(protocol) if not hasattr(obj, m)]
    if missing:
        raise PluginError(f"{where} does not satisfy {protocol.__name__}: missing {', '.join(missing)}")
    for m in _protocol_members(protocol):
        if callable(getattr(protocol, m, None)) and not callable(getattr(obj, m)):
            fail(m, "a method", getattr(obj, m))
    for attr in ("name", "version"):
        if not isinstance(getattr(obj, attr), str) or not getattr(obj, attr):
            fail(attr, "a non-empty string", getattr(obj, attr))
    if kind == "model" and not regression:
        _check_model(obj, fail)
    registered = entry.version_for(**(options or {}))
    if obj.version != registered:
        log_warning(f"{where}: the component's .version {obj.version!r} differs from its registration's "
                    f"{registered!r}; cache keys use the registration's, so bump it there when the output changes")



def _check_model(m: Any, fail) -> None:
    import torch

    from depthsync_tasks.protocols import SigmaSchedule

    if m.output_space not in ("disparity", "depth"):
        fail("output_space", "'disparity' or 'depth'", m.output_space)
    if m.invariance not in ("affine", "scale", "metric"):
        fail("invariance", "'affine', 'scale' or 'metric'", m.invariance)
    for attr in ("latent_channels", "latent_scale", "resolution_multiple"):
        if not _is_pos_int(getattr(m, attr)):
            fail(attr, "a positive int", getattr(m, attr))
    if m.resolution_multiple % m.latent_scale:
        fail("resolution_multiple", f"a multiple of latent_scale {m.latent_scale}", m.resolution_multiple)
    dr = m.default_resolution
    if not (isinstance(dr, (tuple, list)) and len(dr) == 2 and all(_is_pos_int(v) for v in dr)):
        fail("default_resolution", "(height, width) as two positive ints", dr)
    if not hasattr(m.schedule, "sigmas") or not callable(m.schedule.sigmas):
        fail("schedule", "a SigmaSchedule (with sigmas(num_steps))", m.schedule)
    try:
        s = torch.as_tensor(m.schedule.sigmas(3), dtype=torch.float64)
    except Exception as exc:
        fail("schedule.sigmas(3)", f"4 descending noise levels ending in 0 (it raised {one_line(exc)})", show=False)
    if s.shape != (4,) or not torch.isfinite(s).all() or float(s[-1]) != 0.0 or not bool((s[:-1] > s[1:]).all()):
        fail("schedule.sigmas(3)", "4 descending finite noise levels ending in 0",
             [round(float(v), 6) for v in s.flatten()])
    if not isinstance(m.schedule, SigmaSchedule) and not math.isfinite(float(s[0])):  # pragma: no cover
        fail("schedule", "finite sigmas", m.schedule)
    # one tiny round trip: 2 frames at one resolution multiple
    n = m.resolution_multiple
    h = n // m.latent_scale
    try:
        with torch.no_grad():
            lat = m.encode(torch.full((2, n, n), 0.5))
            if tuple(lat.shape) != (2, m.latent_channels, h, h):
                fail("encode", f"latents [T,C,h,w] = (2, {m.latent_channels}, {h}, {h}) for values (2, {n}, {n}) "
                     "(latent_channels, latent_scale)", tuple(lat.shape))
            cond = m.encode_condition(torch.full((2, 3, n, n), 0.5))
            x0 = m.predict_clean(lat + float(s[1]) * torch.randn_like(lat), float(s[1]), cond)
            if tuple(x0.shape) != tuple(lat.shape):
                fail("predict_clean", f"clean latents of the input's shape {tuple(lat.shape)}", tuple(x0.shape))
            out = m.decode(x0)
            if tuple(out.shape) != (2, n, n):
                fail("decode", f"model-space values [T,H,W] = (2, {n}, {n})", tuple(out.shape))
            if not torch.isfinite(out).all():
                fail("decode", "finite values", "non-finite values", show=False)
    except PluginError:
        raise
    except Exception as exc:
        fail("encode/encode_condition/predict_clean/decode", "a round trip on 2 frames at "
             f"{n}x{n} to work (it raised {one_line(exc)})", show=False)
