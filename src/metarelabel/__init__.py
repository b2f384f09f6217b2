"""metarelabel: meta-reinforcement learning with experience relabeling and sample transfer.

The Python API mirrors the command line::

    from metarelabel import make_config, train, load_run

    cfg = make_config("point-robot", preset="fast", seed=1)
    result = train(cfg, run_dir="runs/demo")
    run = load_run(result.run_dir)
    adapter = run.adapter()          # online adaptation to a new task, one episode at a time

Your own task families, strategies and algorithms: :func:`register_family`, :func:`register_strategy`,
:func:`register_algorithm` (:mod:`metarelabel.extend`), or a plugin package (:mod:`metarelabel.plugins`).
"""

from metarelabel._version import __version__
from metarelabel.algorithms import ALGORITHMS, Algorithm, get_algorithm, register_algorithm
from metarelabel.api import Adapter, Run, load_run
from metarelabel.config import ConfigError, RunConfig
from metarelabel.config.presets import apply_overrides, from_dict, make_config
from metarelabel.config.validate import validate
from metarelabel.extend import register_family, register_strategy
from metarelabel.train import TrainResult, train, train_seeds

__all__ = [
    "ALGORITHMS",
    "Adapter",
    "Algorithm",
    "ConfigError",
    "Run",
    "RunConfig",
    "TrainResult",
    "apply_overrides",
    "from_dict",
    "get_algorithm",
    "load_run",
    "make_config",
    "register_algorithm",
    "register_family",
    "register_strategy",
    "train",
    "train_seeds",
    "validate",
    "__version__",
]
