"""Plugin components as the flows use them: named specs, one instance per process, provenance.

A :class:`ComponentSpec` (kind, name, options) is what travels between the command line, the
flows and the Dask workers (plain JSON); :func:`load` builds the component once per process and
keeps it (a base model loads its weights once, not once per window task).
"""
from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field
from typing import Any

from depthsync_plugins import get_registry
from depthsync_plugins.manager import Registry

_LOCK = threading.Lock()
_INSTANCES: dict[tuple[str, str, str], Any] = {}
_REGISTRY: Registry | None = None

KIND_LABEL = {"model": "base model", "tracker": "tracker", "normals": "normal estimator",
              "cameras": "camera estimator"}


def registry() -> Registry:
    """The plugin registry of this process (collected once)."""
    global _REGISTRY
    if _REGISTRY is None:
        _REGISTRY = get_registry()
    return _REGISTRY


@dataclass(frozen=True)
class ComponentSpec:
    """Which component of a kind, with which options (JSON-able)."""

    kind: str
    name: str
    options: dict[str, Any] = field(default_factory=dict)

    def options_json(self) -> str:
        return json.dumps(self.options, sort_keys=True, default=str)

    def version(self) -> str:
        """The version of the component with these options (no instance is built): the registered
        version, or what its ``version_for`` gives, e.g. a digest of the weights file named by a
        ``weights`` option, so that a cache key follows the weights actually used."""
        return registry().get(self.kind, self.name).version_for(**self.options)

    def package(self) -> str:
        return registry().get(self.kind, self.name).package

    def identity(self) -> dict[str, Any]:
        """Name, version and options: what a cache key and the store's attributes record."""
        return {"kind": self.kind, "name": self.name, "version": self.version(), "options": self.options}

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "name": self.name, "options": dict(self.options)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ComponentSpec":
        return cls(d["kind"], d["name"], dict(d.get("options") or {}))


def load(spec: ComponentSpec | dict[str, Any]) -> Any:
    """The component of ``spec``, built on first use in this process and then reused."""
    if isinstance(spec, dict):
        spec = ComponentSpec.from_dict(spec)
    key = (spec.kind, spec.name, spec.options_json())
    with _LOCK:
        obj = _INSTANCES.get(key)
        if obj is None:
            reg = registry()
            obj = _constructed(spec, lambda: reg.create(spec.kind, spec.name, **spec.options))
            if spec.kind == "model" and hasattr(obj, "eval"):
                obj.eval()
            _INSTANCES[key] = obj
        return obj


def _constructed(spec: ComponentSpec, build: Any) -> Any:
    """``build()``, the plugin's constructor (its factory called with its options), within
    ``DEPTHSYNC_PLUGIN_BUILD_TIMEOUT`` (``depthsync_flows.watch``), as its calls are within
    ``DEPTHSYNC_PLUGIN_TIMEOUT``: a constructor that hangs
    (weights read from a stalled mount, a download that never ends) ends in one ``PluginFailure`` line
    instead of holding the command, or its video and lease, for ever."""
    from depthsync_flows import watch
    from depthsync_plugins import PluginFailure

    limit = watch.build_timeout()
    if limit is None:
        return build()
    finished, box = watch.within(limit, build, f"depthsync-build-{spec.name}")
    if not finished:
        try:
            package = spec.package()
        except Exception:  # pragma: no cover - the spec was checked before
            package = "?"
        raise PluginFailure(f"{KIND_LABEL[spec.kind]} {spec.name!r} (package {package}) was not built: its "
                            f"constructor gave no answer after {limit:g} s ({watch.BUILD_TIMEOUT_ENV}); the call is "
                            "abandoned", spec.kind, spec.name, package)
    if "error" in box:
        raise box["error"]
    return box["value"]


def built(kind: str) -> set[tuple[str, str, str]]:
    """The ``(kind, name, options)`` keys of the components of ``kind`` this process has built."""
    with _LOCK:
        return {k for k in _INSTANCES if k[0] == kind}


def clear() -> None:
    """Forget the built components (tests)."""
    global _REGISTRY
    with _LOCK:
        _INSTANCES.clear()
        _REGISTRY = None
