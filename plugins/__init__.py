"""depthsync's plugin surface: hook specifications, the plugin manager and the built-ins.

Import name ``depthsync_plugins`` (folder ``plugins/``). See ``hookspecs`` for the contract.
"""
from depthsync_plugins.hookspecs import Registration, hookimpl, hookspec
from depthsync_plugins.manager import (
    DISABLE_AUTOLOAD_ENV,
    PluginError,
    Registry,
    get_plugin_manager,
    get_registry,
)

__all__ = [
    "DISABLE_AUTOLOAD_ENV",
    "PluginError",
    "Registration",
    "Registry",
    "get_plugin_manager",
    "get_registry",
    "hookimpl",
    "hookspec",
]
