"""The hook specifications: the one contract between depthsync and its plugins.

A plugin is any module or object with functions decorated by ``depthsync_plugins.hookimpl``,
registered either as a built-in or through the entry point group ``depthsync``::

    # pyproject.toml of a third-party package
    [project.entry-points.depthsync]
    my_tracker = "my_package.depthsync_plugin"

Every hook is a ``register_*`` hook: it takes no arguments and returns a list of
:class:`Registration`; depthsync collects the lists of all plugins. Hooks only ever gain
arguments in later versions (an implementation may accept a subset), so plugins keep working.
Names must be unique within a kind: when two plugins register the same name both stay listed by
``depthsync plugins`` (marked as a clash) and only a run that uses that name fails, naming both.
``Registration`` and ``hookimpl`` are imported from ``depthsync_plugins``; the plugin author's guide
is ``docs/plugins.md``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import pluggy

PROJECT = "depthsync"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@dataclass(frozen=True)
class Registration:
    """One component offered by a plugin.

    Attributes:
        name: the name users pass on the command line (``--model NAME``), lower case,
            letters, digits, ``-``, ``_`` and ``.``.
        version: the component's version; it is part of every cache key that uses the component,
            so bump it whenever its output changes.
        factory: ``factory(**options) -> component``. For models the component satisfies
            ``depthsync_tasks.protocols.BaseDepthModel``; for trackers ``PointTracker``; for normal
            estimators ``NormalEstimator``; for camera estimators ``CameraEstimator``. Options come from the
            command line (``--model-option key=value``), each value parsed as JSON when it parses (``3`` -> int,
            ``0.5`` -> float, ``true`` -> bool, ``[1,2]`` -> list), else the string; validate
            them in the factory and raise ``TypeError``/``ValueError`` (a missing file:
            ``FileNotFoundError``) with a message naming the option: the user sees it as one line.
        description: one line shown by ``depthsync plugins``.
        version_for: optional ``version_for(**options) -> str``, the version of the component built
            with these options, for components whose output depends on a file the options name
            (e.g. ``weights=PATH``): return something that changes with the file's content, so a
            cache key follows the weights actually used. Called without building the component;
            when absent, ``version`` is used for every option set.
    """

    name: str
    version: str
    factory: Callable[..., Any] = field(compare=False)
    description: str = ""
    version_for: Callable[..., str] | None = field(default=None, compare=False)


@hookspec
def depthsync_register_models() -> list[Registration]:
    """Return base depth models to register.

    Each ``Registration.factory(**options)`` must return an object satisfying
    ``depthsync_tasks.protocols.BaseDepthModel`` (VE-form denoiser ``predict_clean``, ``encode``,
    ``decode``, ``encode_condition``, a ``SigmaSchedule``, and the attributes ``output_space`` and
    ``invariance``). The factory may be slow (it loads weights); it is only called when the model
    is used.
    """


@hookspec
def depthsync_register_trackers() -> list[Registration]:
    """Return point trackers to register.

    Each ``Registration.factory(**options)`` must return an object satisfying
    ``depthsync_tasks.protocols.PointTracker``: ``track(rgb [T,3,H,W] in [0,1]) -> Tracks`` with
    points ``[N,T,2]`` pixel (x, y) and ``visible [N,T]``.
    """


@hookspec
def depthsync_register_normal_estimators() -> list[Registration]:
    """Return surface normal estimators to register.

    Each ``Registration.factory(**options)`` must return an object satisfying
    ``depthsync_tasks.protocols.NormalEstimator``: ``estimate(rgb [T,3,H,W]) -> [T,3,H,W]`` unit
    normals in camera axes (x right, y down, z forward), or ``None`` to disable the normal loss.
    """


@hookspec
def depthsync_register_camera_estimators() -> list[Registration]:
    """Return camera estimators to register.

    Each ``Registration.factory(**options)`` must return an object satisfying
    ``depthsync_tasks.protocols.CameraEstimator``: ``estimate(frames [T,H,W,3] uint8, intrinsics [3,3] or
    None, workdir) -> Cameras`` with camera-to-world ``poses [T,4,4]``, ``intrinsics [3,3]``,
    ``registered [T]`` bool and an ``info`` dict.
    """
