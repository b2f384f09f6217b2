"""Building a run's config: presets per family, the algorithm's sections, overrides and ``config.json`` files.

Presets are named functions of the family: ``paper`` reproduces the reference configuration (oyster's JSON configs
on top of its ``default.py``), ``fast`` is sized for a 2-core CPU. The algorithm decides the class of the
``agent`` and ``relabel`` sections (``metarelabel/algorithms.py``); :func:`with_algo` switches them, keeping the
settings the new classes share with the old ones.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields, replace
from typing import Any

from metarelabel.algorithms import ALGORITHMS, get_algorithm
from metarelabel.config.overrides import config_help, set_key, unknown
from metarelabel.config.presets_mujoco import MUJOCO_PRESETS
from metarelabel.config.presets_point_robot import DENSE_EVERYWHERE, POINT_ROBOT_PRESETS, Preset, point_robot_fast
from metarelabel.config.schema import ConfigError, EnvConfig, RunConfig
from metarelabel.plugins import load_plugins

PRESET_NAMES: tuple[str, ...] = ("paper", "fast")
PRESETS: dict[str, dict[str, Preset]] = {**POINT_ROBOT_PRESETS, **MUJOCO_PRESETS}
"""Family -> ``{"paper": fn, "fast": fn}``."""


def generic_paper(cfg: RunConfig) -> RunConfig:
    """``paper`` preset of a family registered without presets: the library's defaults (oyster's ``default.py``)
    with the family's default task counts."""
    return cfg


def generic_fast(cfg: RunConfig) -> RunConfig:
    """``fast`` preset of a family registered without presets: the point robot's CPU-sized ``fast`` preset (small
    nets, 40 iterations of 400 gradient steps), every reward kind dense, the family's own default task counts."""
    out = point_robot_fast(cfg)
    return replace(out, env=replace(out.env, n_train_tasks=None, n_test_tasks=None), reward=DENSE_EVERYWHERE)


GENERIC_PRESETS: dict[str, Preset] = {"paper": generic_paper, "fast": generic_fast}
"""What :func:`register_presets` gives a family registered without presets of its own."""


def register_presets(family: str, presets: Mapping[str, Preset] | None = None, *, replace: bool = False) -> None:
    """Give ``family`` its named presets (``{"fast": fn, ...}``, each ``RunConfig -> RunConfig``), so that
    :func:`make_config` and ``--preset`` accept them; None gives :data:`GENERIC_PRESETS`.

    Raises:
        ValueError: ``family`` has presets already (unless ``replace``), or ``presets`` is empty.
        TypeError: a preset is not callable.
    """
    table = dict(GENERIC_PRESETS if presets is None else presets)
    if not table:
        raise ValueError(f"presets of {family!r}: give at least one, or None for the generic ones")
    for name, fn in table.items():
        if not isinstance(name, str) or not name or not callable(fn):
            raise TypeError(f"preset {name!r} of {family!r} must be a name and a callable RunConfig -> RunConfig")
    if family in PRESETS and not replace:
        raise ValueError(f"family {family!r} has presets already (pass replace=True to replace them)")
    PRESETS[family] = table


POLYMORPHIC_SECTIONS: tuple[str, ...] = ("agent", "relabel")
"""Sections whose dataclass the algorithm chooses."""


def _section_classes(algo: str) -> dict[str, type]:
    a = get_algorithm(algo)
    return {"agent": a.agent_config, "relabel": a.strategy_config}


def with_algo(cfg: RunConfig, algo: str) -> RunConfig:
    """``cfg`` for algorithm ``algo`` (an alias resolves to its name): the ``agent`` and ``relabel`` sections become
    the algorithm's classes, keeping the values of the fields the old and new classes share."""
    a = get_algorithm(algo)
    sections = {}
    for name, cls in _section_classes(a.name).items():
        cur = getattr(cfg, name)
        if type(cur) is cls:
            continue
        shared = {f.name: getattr(cur, f.name) for f in fields(cur) if f.name in {g.name for g in fields(cls)}}
        sections[name] = cls(**shared)
    return replace(cfg, algo=a.name, **sections)


def make_config(family: str = "point-robot", preset: str = "fast", algo: str = "pearl", **top: Any) -> RunConfig:
    """Build a preset config for a family and an algorithm. Extra keyword arguments are overrides (``seed=3``)."""
    load_plugins()
    if family not in PRESETS:
        raise ConfigError(unknown("family", family, list(PRESETS)))
    if preset not in PRESETS[family]:
        raise ConfigError(unknown("preset", preset, list(PRESETS[family])))
    # the family preset is written for PEARL's sections; the algorithm's sections keep the settings they share
    family_cfg = PRESETS[family][preset](RunConfig(preset=preset, env=EnvConfig(family=family)))
    cfg = with_algo(family_cfg, algo)
    hook = get_algorithm(algo).preset
    if hook is not None:
        cfg = hook(cfg, family_cfg)
    if top:
        cfg = apply_overrides(cfg, dict(top))
    return cfg


def apply_overrides(cfg: RunConfig, overrides: Mapping[str, Any]) -> RunConfig:
    """Apply ``{"agent.kl_lambda": "0.5", ...}`` (strings are parsed by the field's type).

    ``algo`` is applied first (it decides which keys exist); a key of another strategy than the chosen one is an
    error that says whose setting it is.
    """
    overrides = dict(overrides)
    if "algo" in overrides:
        algo = overrides.pop("algo")
        if not isinstance(algo, str):
            raise ConfigError(f"algo: expected a string, got {algo!r}")
        cfg = with_algo(cfg, algo)
    for key, value in overrides.items():
        try:
            cfg = set_key(cfg, key, value)
        except ConfigError as e:
            raise ConfigError(_whose_setting(cfg, key) or str(e)) from None
    return cfg


def _whose_setting(cfg: RunConfig, key: str) -> str | None:
    """For an unknown ``agent.x`` / ``relabel.x`` key: a message naming the algorithms that do have it."""
    section, _, rest = key.partition(".")
    if section not in POLYMORPHIC_SECTIONS or not rest:
        return None
    mine = _field_names(type(getattr(cfg, section)))
    head = rest.split(".")[0]
    if head in mine:
        return None
    owners = [a.name for a in ALGORITHMS.values() if head in _field_names(_section_classes(a.name)[section])]
    if not owners:
        return None
    have = ", ".join(f"{section}.{n}" for n in sorted(mine)) or "none"
    return (
        f"{key} is not a setting of {cfg.algo} (it belongs to {', '.join(owners)}); "
        f"{cfg.algo}'s {section} settings: {have}"
    )


def _field_names(cls: type) -> set[str]:
    return {f.name for f in fields(cls)}


def from_dict(d: Mapping[str, Any]) -> RunConfig:
    """Rebuild a :class:`RunConfig` from :func:`~metarelabel.config.schema.to_dict` output (or a JSON file), with
    the override type checks. ``config.json`` files of versions before the algorithm registry (a flat ``relabel``
    section with a ``strategy`` field) are read too: the settings their strategy ignored are dropped."""
    if not isinstance(d, Mapping):
        raise ConfigError(f"a config must be a JSON object, got {type(d).__name__}")
    d = dict(d)
    algo = d.pop("algo", RunConfig.algo)
    if not isinstance(algo, str):
        raise ConfigError(f"algo: expected a string, got {algo!r}")
    cfg = with_algo(RunConfig(), algo)
    relabel = d.get("relabel")
    if isinstance(relabel, Mapping) and "strategy" in relabel:  # the flat format of checkpoint format 2
        mine = _field_names(type(cfg.relabel))
        d["relabel"] = {k: v for k, v in relabel.items() if k in mine}
    for k, v in d.items():
        cfg = set_key(cfg, k, v)
    return cfg


def help_rows_by_algorithm() -> list[tuple[str, str, str, tuple[str, ...] | None]]:
    """``(key, type, doc, algorithms)`` of every config key: ``algorithms`` names the algorithms whose config has
    the row's setting, None for a setting of every algorithm (an algorithm-specific section can hold one key
    several times, with a type or meaning of each algorithm's)."""
    load_plugins()
    common = config_help(RunConfig)
    rows: list[tuple[str, str, str, tuple[str, ...] | None]] = []
    for f in fields(RunConfig):
        if f.name not in POLYMORPHIC_SECTIONS:
            rows += [(*r, None) for r in common if r[0] == f.name or r[0].startswith(f.name + ".")]
            continue
        owners: dict[tuple[str, str, str], list[str]] = {}
        for a in ALGORITHMS.values():
            for row in config_help(_section_classes(a.name)[f.name], prefix=f"{f.name}."):
                owners.setdefault(row, []).append(a.name)
        for row, algos in owners.items():
            rows.append((*row, None if len(algos) == len(ALGORITHMS) else tuple(algos)))
    return rows


def help_rows() -> list[tuple[str, str, str]]:
    """``(key, type, doc)`` of every config key; a key of an algorithm-specific section that not every algorithm
    has names the algorithms that have it."""
    return [(key, tp, owned_doc(doc, algos)) for key, tp, doc, algos in help_rows_by_algorithm()]


def owned_doc(doc: str, algorithms: tuple[str, ...] | None) -> str:
    """``doc`` of a help row, prefixed with ``[the algorithms]`` that have the setting when not all do."""
    return doc if algorithms is None else f"[{', '.join(algorithms)}] {doc}"
