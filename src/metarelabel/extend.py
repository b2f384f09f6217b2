"""The public extension points: add your own task families, strategies and algorithms.

From a script, call these before building a config; from an installed package, call them in the function its
``metarelabel.plugins`` entry point names (:mod:`metarelabel.plugins`), and the library finds them everywhere
(``metarelabel list``, ``train``, ``eval``, sweeps, :func:`metarelabel.load_run`)::

    from metarelabel.extend import Algorithm, register_algorithm, register_family

    def register() -> None:
        register_family("line-goal", LineGoal, presets={"fast": line_goal_fast})
        register_algorithm(Algorithm("pearl-swap", PearlAgent, TaskSwapRelabeling, "PEARL + task swaps"))

``docs/extending.md`` walks through a complete plugin package (``examples/plugin``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from metarelabel.algorithms import (
    ALGORITHMS,
    STRATEGIES,
    Algorithm,
    get_algorithm,
    get_strategy,
    register_algorithm,
    register_strategy,
)
from metarelabel.config.presets import GENERIC_PRESETS, PRESETS, Preset, register_presets
from metarelabel.envs.base import TaskFamily
from metarelabel.envs.registry import FAMILIES
from metarelabel.envs.registry import register_family as _register_family_only
from metarelabel.plugins import ENTRY_POINT_GROUP, load_plugins

__all__ = [
    "ALGORITHMS",
    "ENTRY_POINT_GROUP",
    "FAMILIES",
    "GENERIC_PRESETS",
    "PRESETS",
    "STRATEGIES",
    "Algorithm",
    "Preset",
    "get_algorithm",
    "get_strategy",
    "load_plugins",
    "register_algorithm",
    "register_family",
    "register_strategy",
]


def register_family(
    name: str,
    ctor: Callable[..., TaskFamily],
    presets: Mapping[str, Preset] | None = None,
    *,
    replace: bool = False,
) -> None:
    """Register a task family and its config presets.

    Args:
        name: the family's name (``env.family``, ``--family``).
        ctor: the family class, or any callable taking the family's keyword parameters (``env.params``).
        presets: preset name -> ``RunConfig -> RunConfig`` (``--preset``); None gives the generic ``paper`` (the
            library's defaults) and ``fast`` (CPU-sized, dense reward) presets of :data:`GENERIC_PRESETS`.
        replace: allow replacing a family (and its presets) registered under ``name`` before.

    Raises:
        ValueError: on an empty or taken name, or an empty ``presets``.
        TypeError: ``ctor`` or a preset is not callable.
    """
    table = dict(GENERIC_PRESETS if presets is None else presets)
    if not table or not all(isinstance(k, str) and k and callable(v) for k, v in table.items()):
        raise TypeError(f"presets of {name!r} must map non-empty names to callables RunConfig -> RunConfig")
    # presets are checked before anything is registered, so that a failed call leaves both registries unchanged
    if name in PRESETS and name not in FAMILIES and not replace:
        raise ValueError(f"family {name!r} has presets already (pass replace=True to replace them)")
    _register_family_only(name, ctor, replace=replace)
    register_presets(name, table, replace=True)
