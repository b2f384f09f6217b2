"""The typed configuration of a run.

* ``schema.py``: the dataclasses (:class:`RunConfig` and its sections) and :class:`ConfigError`; imports nothing
  else of the library, so every layer can use it;
* ``overrides.py``: ``key=value`` overrides with the fields' type checks;
* ``presets.py``: the ``paper``/``fast`` presets per family (``presets_point_robot.py``, ``presets_mujoco.py``),
  :func:`make_config`, algorithm-aware :func:`apply_overrides` and :func:`from_dict`;
* ``validate.py``: :func:`validate`, the one check of a whole run config.

This package's ``__init__`` exports only the foundation (schema and overrides), so that importing a config type
never imports the algorithm registry. ``make_config``, ``apply_overrides``, ``from_dict`` and ``validate`` are
exported by :mod:`metarelabel` itself and live in ``presets.py`` / ``validate.py``.
"""

from metarelabel.config.overrides import all_keys, config_help, parse_override_args, set_key, set_keys
from metarelabel.config.schema import (
    AgentConfig,
    CollectConfig,
    ConfigError,
    EnvConfig,
    EvalConfig,
    RewardConfig,
    RewardKind,
    RunConfig,
    StrategyConfig,
    flatten_dict,
    to_dict,
)

__all__ = [
    "AgentConfig",
    "CollectConfig",
    "ConfigError",
    "EnvConfig",
    "EvalConfig",
    "RewardConfig",
    "RewardKind",
    "RunConfig",
    "StrategyConfig",
    "all_keys",
    "config_help",
    "flatten_dict",
    "parse_override_args",
    "set_key",
    "set_keys",
    "to_dict",
]
