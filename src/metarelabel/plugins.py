"""Plugins: installed packages that add task families, algorithms and strategies to the library.

A plugin package declares one or more entry points in the group :data:`ENTRY_POINT_GROUP` of its
``pyproject.toml``::

    [project.entry-points."metarelabel.plugins"]
    my-plugin = "my_plugin:register"

The entry point names a callable taking no arguments (or a module, whose import is the registration). It is
called once, the first time a registry is read (:func:`metarelabel.envs.registry.family_names`,
:func:`metarelabel.algorithms.get_algorithm`, :func:`metarelabel.config.presets.make_config`, ...), so the plugin's
families, presets, algorithms and strategies appear in ``metarelabel list``, ``metarelabel train``, sweeps,
``metarelabel eval`` and the Python API without a launcher script. It registers them with the public functions
:func:`metarelabel.extend.register_family`, :func:`metarelabel.extend.register_algorithm` and
:func:`metarelabel.extend.register_strategy`.

A plugin that fails to load (an import error, a name that is already taken) does not stop the library: its
error is reported as one warning line and kept in :data:`PLUGIN_ERRORS`. ``METARELABEL_NO_PLUGINS=1`` in the
environment skips plugins altogether (e.g. to check whether a plugin is the cause of a problem).

This module imports nothing of the library, so that every registry can call :func:`load_plugins`.
"""

from __future__ import annotations

import os
import warnings
from importlib import metadata
from typing import Any

ENTRY_POINT_GROUP = "metarelabel.plugins"
"""The entry-point group a plugin package registers itself in."""

DISABLE_ENV = "METARELABEL_NO_PLUGINS"
"""Environment variable: set to ``1`` to load no plugin."""

LOADED: dict[str, str] = {}
"""Entry-point name -> its value (``module:attr``) of every plugin loaded without error."""

PLUGIN_ERRORS: dict[str, str] = {}
"""Entry-point name -> one-line error of every plugin that failed to load."""

_state = {"done": False}


class PluginWarning(UserWarning):
    """A plugin failed to load (the message names it and says why)."""


def _entry_points() -> list[Any]:
    return list(metadata.entry_points(group=ENTRY_POINT_GROUP))


def load_plugins(force: bool = False) -> dict[str, str]:
    """Load every plugin of :data:`ENTRY_POINT_GROUP` once (idempotent; ``force`` loads them again).

    Returns:
        :data:`LOADED`, the plugins loaded so far.
    """
    if _state["done"] and not force:
        return LOADED
    _state["done"] = True  # before loading: a plugin that reads a registry must not load the plugins again
    if os.environ.get(DISABLE_ENV, "") not in ("", "0"):
        return LOADED
    for ep in sorted(_entry_points(), key=lambda e: e.name):
        if ep.name in LOADED and not force:
            continue
        try:
            obj = ep.load()
            if callable(obj):
                obj()
        except Exception as e:  # a broken plugin must not break the library: report it on one line
            msg = f"{type(e).__name__}: {e}".replace("\n", " ")
            PLUGIN_ERRORS[ep.name] = msg
            warnings.warn(f"metarelabel plugin {ep.name!r} ({ep.value}) failed to load: {msg}", PluginWarning, 2)
            continue
        PLUGIN_ERRORS.pop(ep.name, None)
        LOADED[ep.name] = ep.value
    return LOADED
