"""depthsync's plugin surface: hook specifications, the plugin manager and the built-ins.

Import name ``depthsync_plugins`` (folder ``plugins/``). See ``hookspecs`` for the contract and
``docs/plugins.md`` for the plugin author's guide. A plugin imports ``Registration`` and ``hookimpl``
from here: ``from depthsync_plugins import Registration, hookimpl``.
"""
from depthsync_plugins.hookspecs import Registration, hookimpl, hookspec
from depthsync_plugins.entries import PluginError, PluginFailure
from depthsync_plugins.manager import (
    DISABLE_AUTOLOAD_ENV,
    Registry,
    get_plugin_manager,
    get_registry,
)

__all__ = [
    "DISABLE_AUTOLOAD_ENV",
    "PluginError",
    "PluginFailure",
    "Registration",
    "Registry",
    "get_plugin_manager",
    "get_registry",
    "hookimpl",
    "hookspec",
]
