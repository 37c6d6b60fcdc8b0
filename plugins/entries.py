"""What the plugin manager and the component checks share: the component kinds and their hooks,
the registry's entries, the plugin errors and the one warning channel.

Its own module so that :mod:`depthsync_plugins.manager` (finding plugins) and
:mod:`depthsync_plugins.checks` (checking what they build) both import it and not each other.
"""
from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from typing import Any

from depthsync_plugins.hookspecs import Registration
from depthsync_tasks.protocols import BaseDepthModel, CameraEstimator, NormalEstimator, PointTracker

#: kind -> (the hook that registers it, the protocol a built component must satisfy)
KINDS = {
    "model": ("depthsync_register_models", BaseDepthModel),
    "tracker": ("depthsync_register_trackers", PointTracker),
    "normals": ("depthsync_register_normal_estimators", NormalEstimator),
    "cameras": ("depthsync_register_camera_estimators", CameraEstimator),
}

KIND_LABEL = {"model": "base model", "tracker": "tracker", "normals": "normal estimator",
              "cameras": "camera estimator"}

HOOK_NAMES = tuple(h for h, _ in KINDS.values())

log = logging.getLogger("depthsync.plugins")


class _StderrHandler(logging.Handler):
    """Plugin warnings as plain lines on the stderr of the moment (not through whatever handlers
    Prefect or a host application put on the root logger)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            print(record.getMessage(), file=sys.stderr, flush=True)
        except Exception:  # pragma: no cover - a closed stderr
            pass


if not any(isinstance(h, _StderrHandler) for h in log.handlers):
    log.addHandler(_StderrHandler())
log.propagate = False


def log_warning(msg: str) -> None:
    log.warning("depthsync: warning: %s", msg)


def one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"


class PluginError(RuntimeError):
    """A plugin is broken or two plugins conflict; the message names them."""


class PluginFailure(PluginError):
    """A plugin failed while it ran (it raised, or returned output that breaks its contract).

    The message is the one line the user sees:
    ``tracker 'X' (package P V) failed on video Y: <message>``. Exit status 3 on the command line.
    """

    def __init__(self, message: str, kind: str = "", name: str = "", package: str = "", video: str = ""):
        super().__init__(message)
        self.kind, self.name, self.package, self.video = kind, name, package, video

    def __reduce__(self):  # picklable across Dask workers
        return (type(self), (str(self), self.kind, self.name, self.package, self.video))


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

    @property
    def label(self) -> str:
        """``tracker 'lk' (package depthsync 0.1.0)``: how messages name the component."""
        return f"{KIND_LABEL[self.kind]} {self.name!r} (package {self.package})"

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
            "status": "ok",
        }
