"""The plugin manager: built-ins first, then the ``depthsync`` entry point group, one by one.

* A plugin whose entry point fails to import, that implements a hook depthsync does not know
  (a misspelt name gets a "did you mean ..." suggestion), or whose ``register_*`` hook raises or
  returns something other than a list of :class:`Registration` is **broken**: it is skipped with
  one warning naming its entry point and package, and ``depthsync plugins`` lists it as broken.
  Asking for a component that is not registered while a plugin is broken names the broken plugin.
* Two plugins registering one name **clash**: both stay listed (``depthsync plugins`` marks the
  clash) and only using that name fails, naming both plugins and packages.
* A component is checked against its protocol when it is built (:meth:`Registry.create`): every
  attribute and method, the values of ``output_space`` / ``invariance`` / the latent geometry, and
  for a base model one tiny encode / condition / denoise / decode round trip; the message names the
  attribute, the plugin, its package and what was expected.

Set ``DEPTHSYNC_DISABLE_PLUGIN_AUTOLOAD=1`` to skip entry points (only the built-ins and plugins
registered by hand are used). Set ``DEPTHSYNC_TRACE_HOOKS=1`` to print every hook call and what
was loaded to stderr.
"""
from __future__ import annotations

import difflib
import logging
import os
import re
import sys
from dataclasses import dataclass, field
from typing import Any, Iterable

import pluggy

from depthsync_plugins import hookspecs
from depthsync_plugins.hookspecs import PROJECT, Registration
from depthsync_plugins.checks import check_component
from depthsync_plugins.entries import (
    HOOK_NAMES,
    KIND_LABEL,
    KINDS,
    Entry,
    PluginError,
    log,
    log_warning,
    one_line,
)

DISABLE_AUTOLOAD_ENV = "DEPTHSYNC_DISABLE_PLUGIN_AUTOLOAD"


TRACE_ENV = "DEPTHSYNC_TRACE_HOOKS"


ENTRY_POINT_GROUP = PROJECT


_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9._-]*$")


def _trace(msg: str) -> None:
    print(f"depthsync: trace: {msg.rstrip()}", file=sys.stderr, flush=True)


@dataclass
class BrokenPlugin:
    """A plugin that was skipped: its entry point, package and why."""

    entry_point: str
    package: str
    error: str
    kinds: tuple[str, ...] = ()

    def describe(self) -> str:
        return f"plugin entry point {self.entry_point!r} (package {self.package}) is broken: {self.error}"

    def as_dict(self) -> dict[str, str]:
        return {"kind": "plugin", "name": self.entry_point, "version": "?", "package": self.package,
                "plugin": self.entry_point, "description": self.error, "status": "broken"}


def _suggest(name: str) -> str:
    close = difflib.get_close_matches(name, HOOK_NAMES, n=1, cutoff=0.6)
    return f" (did you mean {close[0]}?)" if close else f"; expected one of {', '.join(HOOK_NAMES)}"


def _unknown_hooks(pm: pluggy.PluginManager, plugin: Any) -> list[str]:
    out = []
    for impl_caller in pm.get_hookcallers(plugin) or []:
        if not impl_caller.has_spec():
            out.append(impl_caller.name)
    return sorted(out)


def _broken_list(pm: pluggy.PluginManager) -> list[BrokenPlugin]:
    if not hasattr(pm, "depthsync_broken"):
        pm.depthsync_broken = []  # type: ignore[attr-defined]
    return pm.depthsync_broken  # type: ignore[attr-defined]


def _distributions(pm: pluggy.PluginManager) -> list[tuple[Any, Any]]:
    """``(plugin, distribution)`` of every plugin registered from an entry point. pluggy records
    these only in its own ``load_setuptools_entrypoints``, which stops at the first plugin that
    fails to import; depthsync loads them one by one and keeps the record itself."""
    if not hasattr(pm, "depthsync_distributions"):
        pm.depthsync_distributions = []  # type: ignore[attr-defined]
    return pm.depthsync_distributions  # type: ignore[attr-defined]


def _dist_label(dist: Any) -> str:
    try:
        return f"{dist.metadata['name']} {dist.version}"
    except Exception:  # pragma: no cover - odd metadata
        return "?"


def _load_entrypoints(pm: pluggy.PluginManager) -> None:
    """pluggy's ``load_setuptools_entrypoints``, one entry point at a time: a failing one is
    recorded as broken and skipped instead of stopping every other plugin."""
    import importlib.metadata

    for dist in list(importlib.metadata.distributions()):
        for ep in dist.entry_points:
            if ep.group != ENTRY_POINT_GROUP or pm.has_plugin(ep.name) or pm.is_blocked(ep.name):
                continue
            label = f"{ep.name} = {ep.value}"
            package = _dist_label(dist)
            try:
                plugin = ep.load()
            except BaseException as exc:  # an import that fails, even with SystemExit, must not stop us
                if isinstance(exc, KeyboardInterrupt):
                    raise
                _mark_broken(pm, BrokenPlugin(label, package, f"import failed: {one_line(exc)}"))
                continue
            try:
                pm.register(plugin, name=ep.name)
            except Exception as exc:
                _mark_broken(pm, BrokenPlugin(label, package, f"cannot be registered: {one_line(exc)}"))
                continue
            _distributions(pm).append((plugin, dist))
            unknown = _unknown_hooks(pm, plugin)
            if unknown:
                pm.unregister(plugin)
                _mark_broken(pm, BrokenPlugin(label, package, "; ".join(
                    f"unknown hook {u}{_suggest(u)}" for u in unknown)))


def _mark_broken(pm: pluggy.PluginManager, broken: BrokenPlugin) -> None:
    _broken_list(pm).append(broken)
    log_warning(f"{broken.describe()}; skipped")


def get_plugin_manager(load_entrypoints: bool | None = None, extra: Iterable[Any] = ()) -> pluggy.PluginManager:
    """A fresh plugin manager with the hook specifications, the built-ins and (unless disabled) the
    plugins of the ``depthsync`` entry point group; ``extra`` plugins are registered last.

    Broken entry points are skipped (``pm.depthsync_broken``); a plugin registered by hand through
    ``extra`` that is invalid (e.g. a misspelt hook) raises :class:`PluginError` at once."""
    from depthsync_plugins import builtin

    pm = pluggy.PluginManager(PROJECT)
    pm.add_hookspecs(hookspecs)
    pm.register(builtin, name="depthsync.builtin")
    _broken_list(pm)
    if load_entrypoints is None:
        load_entrypoints = not os.environ.get(DISABLE_AUTOLOAD_ENV)
    if load_entrypoints:
        _load_entrypoints(pm)
    for plugin in extra:
        try:
            pm.register(plugin, name=getattr(plugin, "__name__", None) or type(plugin).__name__)
        except pluggy.PluginValidationError as exc:
            raise PluginError(f"plugin {_plugin_label(pm, plugin)}: {exc}") from exc
        unknown = _unknown_hooks(pm, plugin)
        if unknown:
            label = _plugin_label(pm, plugin)
            pm.unregister(plugin)
            raise PluginError(f"plugin {label}: " + "; ".join(f"unknown hook {u}{_suggest(u)}" for u in unknown))
    if os.environ.get(TRACE_ENV):
        pm.trace.root.setwriter(lambda msg: _trace(f"hook: {msg}"))
        pm.enable_tracing()
        for p in pm.get_plugins():
            _trace(f"plugin loaded: {pm.get_name(p)} ({_plugin_package(pm, p)})")
        for b in _broken_list(pm):
            _trace(f"plugin skipped: {b.describe()}")
    return pm


def _plugin_label(pm: pluggy.PluginManager, plugin: Any) -> str:
    name = pm.get_name(plugin) if pm.is_registered(plugin) else None
    return name or getattr(plugin, "__name__", None) or repr(plugin)


def _plugin_package(pm: pluggy.PluginManager, plugin: Any) -> str:
    for p, dist in _distributions(pm):
        if p is plugin:
            return _dist_label(dist)
    if pm.get_name(plugin) == "depthsync.builtin":
        from importlib.metadata import PackageNotFoundError, version

        try:
            return f"depthsync {version('depthsync')}"
        except PackageNotFoundError:
            return "depthsync"
    mod = getattr(plugin, "__module__", None) or getattr(plugin, "__name__", "")
    return str(mod).split(".")[0] or "?"


@dataclass
class Registry:
    """Every registered component, by kind and name; the broken plugins and the name clashes."""

    entries: dict[str, dict[str, Entry]] = field(default_factory=lambda: {k: {} for k in KINDS})
    #: kind -> name -> every entry registering that name (two or more)
    clashes: dict[str, dict[str, list[Entry]]] = field(default_factory=lambda: {k: {} for k in KINDS})
    broken: list[BrokenPlugin] = field(default_factory=list)

    def names(self, kind: str) -> list[str]:
        return sorted(self.entries[kind])

    def clash_message(self, kind: str, name: str) -> str:
        who = " and by ".join(f"plugin {e.plugin_name!r} ({e.package})" for e in self.clashes[kind][name])
        return (f"{KIND_LABEL[kind]} name {name!r} is registered twice: by {who}; uninstall one of the packages "
                "or block one plugin")

    def get(self, kind: str, name: str) -> Entry:
        """The entry of ``name``; ``KeyError`` for an unknown name (naming broken plugins that may
        have offered it), :class:`PluginError` for a name two plugins register."""
        if kind not in self.entries:
            raise KeyError(f"unknown plugin kind {kind!r}; expected one of {', '.join(KINDS)}")
        if name in self.clashes[kind]:
            raise PluginError(self.clash_message(kind, name))
        try:
            return self.entries[kind][name]
        except KeyError:
            label = KIND_LABEL[kind]
            msg = f"unknown {label} {name!r}; expected one of {', '.join(self.names(kind)) or '(none registered)'}"
            suspects = [b for b in self.broken if not b.kinds or kind in b.kinds]
            if suspects:
                msg += "; it may come from a plugin that failed to load: " + "; ".join(b.describe() for b in suspects)
            raise KeyError(msg) from None

    def create(self, kind: str, name: str, **options: Any) -> Any:
        """Build the component and check it satisfies its protocol (see :func:`check_component`)."""
        entry = self.get(kind, name)
        obj = entry.registration.factory(**options)
        check_component(entry, obj, options)
        return obj

    def all(self) -> list[Entry]:
        """Every entry (clashing ones included), by kind then name."""
        out = []
        for kind in KINDS:
            for name in sorted(set(self.entries[kind]) | set(self.clashes[kind])):
                out.extend(self.clashes[kind].get(name) or [self.entries[kind][name]])
        return out

    def rows(self) -> list[dict[str, str]]:
        """What ``depthsync plugins`` lists: every entry with its status (``ok`` or ``clash: ...``),
        then every broken plugin (status ``broken``)."""
        rows = []
        for e in self.all():
            d = e.as_dict()
            if e.name in self.clashes[e.kind]:
                others = [o for o in self.clashes[e.kind][e.name] if o is not e]
                d["status"] = "clash with " + ", ".join(f"{o.plugin_name!r} ({o.package})" for o in others)
            rows.append(d)
        return rows + [b.as_dict() for b in self.broken]

    def check_all(self) -> list[dict[str, str]]:
        """Build every component with its default options and check it (``depthsync plugins --check``):
        one row per component with ``result`` ``ok``, ``broken``, ``clash`` or ``failed`` and a message."""
        out = []
        for e in self.all():
            row = {"kind": e.kind, "name": e.name, "version": e.version, "package": e.package}
            if e.name in self.clashes[e.kind]:
                out.append({**row, "result": "clash", "message": self.clash_message(e.kind, e.name)})
                continue
            try:
                with _collect_warnings() as seen:
                    self.create(e.kind, e.name)
            except PluginError as exc:
                out.append({**row, "result": "failed", "message": " ".join(str(exc).split())})
            except Exception as exc:
                out.append({**row, "result": "failed",
                            "message": f"{e.label}: building it with default options failed: {one_line(exc)}"})
            else:
                out.append({**row, "result": "ok", "message": "; ".join(seen)})
        for b in self.broken:
            out.append({"kind": "plugin", "name": b.entry_point, "version": "?", "package": b.package,
                        "result": "broken", "message": b.describe()})
        return out


class _collect_warnings:
    """Collect the warnings :func:`check_component` logs (for ``plugins --check``), still logging them."""

    def __enter__(self):
        self.seen: list[str] = []
        self.handler = logging.Handler()
        self.handler.emit = lambda rec: self.seen.append(rec.getMessage().replace("depthsync: warning: ", ""))
        log.addHandler(self.handler)
        return self.seen

    def __exit__(self, *exc):
        log.removeHandler(self.handler)
        return False


def get_registry(pm: pluggy.PluginManager | None = None) -> Registry:
    """Collect the registrations of every plugin. A plugin whose hook raises or returns something
    that is not a list of valid :class:`Registration` is broken (skipped, one warning); a name
    registered twice is a clash (both kept, :meth:`Registry.get` of that name fails)."""
    pm = pm or get_plugin_manager()
    reg = Registry(broken=list(_broken_list(pm)))
    collected: list[tuple[str, Any, list[Registration]]] = []
    bad: dict[int, str] = {}
    for kind, (hook_name, _) in KINDS.items():
        hook = getattr(pm.hook, hook_name)
        for impl in hook.get_hookimpls():  # registration order: built-ins first
            if id(impl.plugin) in bad:
                continue
            try:
                result = impl.function()
                if result is None:
                    result = []
                if isinstance(result, Registration):
                    result = [result]
                result = list(result)
                for item in result:
                    if not isinstance(item, Registration):
                        raise PluginError(f"{hook_name}() must return a list of Registration, got {item!r}")
                    if not isinstance(item.name, str) or not _NAME_RE.match(item.name):
                        raise PluginError(f"{kind} name {item.name!r} must be lower case letters, digits, "
                                          "'.', '-', '_'")
                    if not isinstance(item.version, str) or not item.version:
                        raise PluginError(f"{kind} {item.name!r}: version must be a non-empty string, "
                                          f"got {item.version!r}")
                    if not callable(item.factory):
                        raise PluginError(f"{kind} {item.name!r}: factory must be callable, got {item.factory!r}")
            except Exception as exc:
                why = str(exc) if isinstance(exc, PluginError) else f"{hook_name}() raised {one_line(exc)}"
                bad[id(impl.plugin)] = impl.plugin_name
                b = BrokenPlugin(impl.plugin_name, _plugin_package(pm, impl.plugin), why, (kind,))
                reg.broken.append(b)
                log_warning(f"{b.describe()}; skipped")
                continue
            if os.environ.get(TRACE_ENV):
                _trace(f"hook: {hook_name}() of plugin {impl.plugin_name!r} -> "
                       f"{', '.join(r.name for r in result) or 'nothing'}")
            collected.append((kind, impl, result))
    for kind, impl, result in collected:
        if id(impl.plugin) in bad:  # broken in another hook: skip all of it
            continue
        package = _plugin_package(pm, impl.plugin)
        for item in result:
            entry = Entry(kind, item, impl.plugin_name, package)
            if item.name in reg.clashes[kind]:
                reg.clashes[kind][item.name].append(entry)
            elif item.name in reg.entries[kind]:
                reg.clashes[kind][item.name] = [reg.entries[kind][item.name], entry]
            else:
                reg.entries[kind][item.name] = entry
    for kind in KINDS:
        for name in reg.clashes[kind]:
            log_warning(reg.clash_message(kind, name) + f"; a run that uses {name!r} fails")
    return reg
