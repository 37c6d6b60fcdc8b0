"""The plugin manager: built-ins first, then the ``depthsync`` entry point group.

Set ``DEPTHSYNC_DISABLE_PLUGIN_AUTOLOAD=1`` to skip entry points (only the built-ins and plugins
registered by hand are used). Set ``DEPTHSYNC_TRACE_HOOKS=1`` to log every hook call.
"""
from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from typing import Any, Iterable

import pluggy
from depthsync_plugins import hookspecs
from depthsync_plugins.hookspecs import PROJECT, Registration

from depthsync_tasks.protocols import BaseDepthModel, NormalEstimator, PointTracker

DISABLE_AUTOLOAD_ENV = "DEPTHSYNC_DISABLE_PLUGIN_AUTOLOAD"
TRACE_ENV = "DEPTHSYNC_TRACE_HOOKS"
ENTRY_POINT_GROUP = PROJECT

log = logging.getLogger("depthsync.plugins")

KINDS = {
    "model": ("depthsync_register_models", BaseDepthModel),
    "tracker": ("depthsync_register_trackers", PointTracker),
    "normals": ("depthsync_register_normal_estimators", NormalEstimator),
}
_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9._-]*$")


class PluginError(RuntimeError):
    """A plugin is broken or two plugins conflict; the message names them."""


def get_plugin_manager(load_entrypoints: bool | None = None, extra: Iterable[Any] = ()) -> pluggy.PluginManager:
    """A fresh plugin manager with the hook specifications, the built-ins and (unless disabled) the
    plugins of the ``depthsync`` entry point group; ``extra`` plugins are registered last."""
    from depthsync_plugins import builtin

    pm = pluggy.PluginManager(PROJECT)
    pm.add_hookspecs(hookspecs)
    pm.register(builtin, name="depthsync.builtin")
    if load_entrypoints is None:
        load_entrypoints = not os.environ.get(DISABLE_AUTOLOAD_ENV)
    if load_entrypoints:
        try:
            pm.load_setuptools_entrypoints(ENTRY_POINT_GROUP)
        except pluggy.PluginValidationError as exc:
            raise PluginError(f"plugin {exc.plugin!r} from entry point group {ENTRY_POINT_GROUP!r}: {exc}") from exc
        except Exception as exc:  # an entry point that fails to import
            raise PluginError(f"loading a plugin of entry point group {ENTRY_POINT_GROUP!r} failed: {exc}") from exc
    for plugin in extra:
        try:
            pm.register(plugin)
        except pluggy.PluginValidationError as exc:
            raise PluginError(f"plugin {_plugin_label(pm, plugin)}: {exc}") from exc
    if os.environ.get(TRACE_ENV):
        pm.trace.root.setwriter(lambda msg: log.info("hook: %s", msg.rstrip()))
        pm.enable_tracing()
    # unknown hooks (typos such as depthsync_register_model) fail at start-up
    try:
        pm.check_pending()
    except pluggy.PluginValidationError as exc:
        raise PluginError(f"plugin {_plugin_label(pm, exc.plugin)}: {exc}") from exc
    return pm


def _plugin_label(pm: pluggy.PluginManager, plugin: Any) -> str:
    name = pm.get_name(plugin) if pm.is_registered(plugin) else None
    return name or getattr(plugin, "__name__", None) or repr(plugin)


def _plugin_package(pm: pluggy.PluginManager, plugin: Any) -> str:
    for p, dist in pm.list_plugin_distinfo():
        if p is plugin:
            return f"{dist.project_name} {dist.version}"
    if pm.get_name(plugin) == "depthsync.builtin":
        from importlib.metadata import PackageNotFoundError, version

        try:
            return f"depthsync {version('depthsync')}"
        except PackageNotFoundError:
            return "depthsync"
    mod = getattr(plugin, "__module__", None) or getattr(plugin, "__name__", "")
    return str(mod).split(".")[0] or "?"


@dataclass
class Entry:
    kind: str
    registration: Registration
    plugin_name: str
    package: str

    @property
    def name(self) -> str:
        return self.registration.name

    @property
    def version(self) -> str:
        return self.registration.version

    def version_for(self, **options: Any) -> str:
        """The version with these options (``Registration.version_for``, else ``version``)."""
        fn = self.registration.version_for
        if fn is None:
            return self.version
        try:
            v = fn(**options)
        except TypeError as exc:
            raise PluginError(f"{self.kind} {self.name!r}: bad options {sorted(options)}: {exc}") from None
        if not isinstance(v, str) or not v:
            raise PluginError(f"{self.kind} {self.name!r}: version_for returned {v!r}, expected a non-empty string")
        return v

    def as_dict(self) -> dict[str, str]:
        return {
            "kind": self.kind,
            "name": self.name,
            "version": self.version,
            "package": self.package,
            "plugin": self.plugin_name,
            "description": self.registration.description,
        }


@dataclass
class Registry:
    """Every registered component, by kind and name."""

    entries: dict[str, dict[str, Entry]] = field(default_factory=lambda: {k: {} for k in KINDS})

    def names(self, kind: str) -> list[str]:
        return sorted(self.entries[kind])

    def get(self, kind: str, name: str) -> Entry:
        if kind not in self.entries:
            raise KeyError(f"unknown plugin kind {kind!r}; expected one of {', '.join(KINDS)}")
        try:
            return self.entries[kind][name]
        except KeyError:
            label = {"model": "base model", "tracker": "tracker", "normals": "normal estimator"}[kind]
            raise KeyError(
                f"unknown {label} {name!r}; expected one of {', '.join(self.names(kind)) or '(none registered)'}"
            ) from None

    def create(self, kind: str, name: str, **options: Any) -> Any:
        """Build the component and check it satisfies its protocol."""
        entry = self.get(kind, name)
        obj = entry.registration.factory(**options)
        protocol = KINDS[kind][1]
        if not isinstance(obj, protocol):
            missing = [m for m in _protocol_members(protocol) if not hasattr(obj, m)]
            raise PluginError(
                f"{kind} {name!r} from plugin {entry.plugin_name!r} does not satisfy {protocol.__name__}: "
                f"missing {', '.join(missing)}"
            )
        return obj

    def all(self) -> list[Entry]:
        return [e for kind in KINDS for _, e in sorted(self.entries[kind].items())]


def _protocol_members(protocol: type) -> list[str]:
    names = set(getattr(protocol, "__annotations__", {}))
    names |= {n for n, v in vars(protocol).items() if callable(v) and not n.startswith("_")}
    return sorted(names)


def get_registry(pm: pluggy.PluginManager | None = None) -> Registry:
    """Collect the registrations of every plugin; duplicate names fail naming both plugins."""
    pm = pm or get_plugin_manager()
    reg = Registry()
    for kind, (hook_name, _) in KINDS.items():
        hook = getattr(pm.hook, hook_name)
        for impl in hook.get_hookimpls():
            plugin_name = impl.plugin_name
            try:
                result = impl.function()
            except Exception as exc:
                raise PluginError(f"plugin {plugin_name!r} failed in {hook_name}(): {exc}") from exc
            if result is None:
                continue
            if isinstance(result, Registration):
                result = [result]
            for item in result:
                if not isinstance(item, Registration):
                    raise PluginError(
                        f"plugin {plugin_name!r}: {hook_name}() must return a list of Registration, got {item!r}"
                    )
                if not _NAME_RE.match(item.name):
                    raise PluginError(
                        f"plugin {plugin_name!r}: {kind} name {item.name!r} must be lower case letters, digits, '.', '-', '_'"
                    )
                if item.name in reg.entries[kind]:
                    other = reg.entries[kind][item.name]
                    raise PluginError(
                        f"{kind} name {item.name!r} is registered twice: by plugin {other.plugin_name!r} "
                        f"({other.package}) and by plugin {plugin_name!r} ({_plugin_package(pm, impl.plugin)})"
                    )
                reg.entries[kind][item.name] = Entry(kind, item, plugin_name, _plugin_package(pm, impl.plugin))
    return reg
