"""metarelabel plugin example: the ``example-line`` family and the ``pearl-swap`` algorithm.

:func:`register` is what the ``metarelabel.plugins`` entry point of this package names; the library calls it once,
the first time one of its registries is read.
"""

from __future__ import annotations

from dataclasses import replace

from metarelabel.config import RunConfig

__all__ = ["register"]


def line_fast(cfg: RunConfig) -> RunConfig:
    """The generic ``fast`` preset, shortened: the family is easy (20 iterations of 200 gradient steps)."""
    from metarelabel.extend import GENERIC_PRESETS

    cfg = GENERIC_PRESETS["fast"](cfg)
    return replace(cfg, collect=replace(cfg.collect, num_iterations=20, num_train_steps_per_itr=200))


def register() -> None:
    """Register the family (with its presets), the strategy and the algorithm that uses it."""
    from metarelabel.agents.pearl import PearlAgent
    from metarelabel.extend import GENERIC_PRESETS, Algorithm, register_algorithm, register_family, register_strategy
    from metarelabel_example_plugin.family import LineGoal
    from metarelabel_example_plugin.strategy import TaskSwapRelabeling

    register_family("example-line", LineGoal, presets={"fast": line_fast, "paper": GENERIC_PRESETS["paper"]})
    register_strategy(TaskSwapRelabeling)
    register_algorithm(
        Algorithm("pearl-swap", PearlAgent, TaskSwapRelabeling, "PEARL + task-swap relabeling (example plugin)")
    )
