"""MQL's version of every family preset (REFERENCE Part B §5; ``docs/baselines.md``).

A family preset is written for PEARL's sections, and :func:`~metarelabel.config.presets.with_algo` hands MQL the
settings the two share: ``net_size``, ``n_layers``, ``discount`` and ``soft_target_tau``. On the reference-sized
presets (:data:`REFERENCE_SIZED`) that gave MQL PEARL's three hidden layers, while the reference's actor and
critic are always two layers of 300 (``models/networks.py``, ``--hidden_sizes 300 300`` in every released command).
:func:`mql_preset` puts MQL's own network back there and, for the families the reference released a command for
(``run_script.py``), that command's settings (:data:`RELEASED`). The CPU-sized presets keep the family's small
networks and :class:`~metarelabel.agents.mql.MQLConfig`'s defaults (the cheetah-vel command's).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from metarelabel.config.schema import RunConfig

REFERENCE_SIZED = frozenset({"paper", "dense"})
"""Presets sized as the papers' runs (``dense``: DRaT's dense point-robot-params family); the others are CPU-sized."""

NET = {"net_size": 300, "n_layers": 2}
"""The reference's actor and critic: two hidden layers of 300 (its networks have exactly two)."""

RELEASED: dict[str, dict[str, Any]] = {
    "cheetah-vel": {
        "policy_delay": 2, "expl_noise": 0.3, "target_noise": 0.3, "history_length": 20, "context_hidden": 15,
        "beta_clip": 1.0, "lam_csc": 0.1, "snap_iter_nums": 10, "main_snap_iter_nums": 100, "lr": 1e-3,
        "sample_mult": 5, "enable_beta_obs_cxt": False,
    },
    "cheetah-dir": {
        "policy_delay": 2, "expl_noise": 0.3, "target_noise": 0.3, "history_length": 20, "context_hidden": 20,
        "beta_clip": 1.5, "lam_csc": 0.5, "snap_iter_nums": 10, "main_snap_iter_nums": 50, "lr": 3e-4,
        "sample_mult": 10, "enable_beta_obs_cxt": False,
    },
    "ant-dir": {
        "policy_delay": 4, "expl_noise": 0.2, "target_noise": 0.4, "history_length": 25, "context_hidden": 30,
        "beta_clip": 1.2, "lam_csc": 0.05, "snap_iter_nums": 5, "main_snap_iter_nums": 400, "lr": 3e-4,
        "sample_mult": 5, "enable_beta_obs_cxt": False,
    },
    "ant-goal": {
        "policy_delay": 4, "expl_noise": 0.3, "target_noise": 0.3, "history_length": 40, "context_hidden": 40,
        "beta_clip": 2.0, "lam_csc": 0.1, "snap_iter_nums": 10, "main_snap_iter_nums": 150, "lr": 4e-4,
        "sample_mult": 1, "enable_beta_obs_cxt": True,
    },
    "humanoid-dir": {
        "policy_delay": 3, "expl_noise": 0.2, "target_noise": 0.3, "history_length": 15, "context_hidden": 20,
        "beta_clip": 2.0, "lam_csc": 0.1, "snap_iter_nums": 5, "main_snap_iter_nums": 15, "lr": 3e-4,
        "sample_mult": 5, "enable_beta_obs_cxt": True,
    },
    "walker2d-params": {
        "policy_delay": 3, "expl_noise": 0.2, "target_noise": 0.2, "history_length": 10, "context_hidden": 30,
        "beta_clip": 1.1, "lam_csc": 0.06, "snap_iter_nums": 10, "main_snap_iter_nums": 400, "lr": 8e-4,
        "sample_mult": 5, "enable_beta_obs_cxt": True,
    },
}  # fmt: skip
"""Family -> the MQL settings of the reference's released command for it (``run_script.py``: ``policy_freq``,
``expl_noise``, ``policy_noise``, ``history_length``, ``hiddens_conext``, ``beta_clip``, ``lam_csc``,
``snap_iter_nums``, ``main_snap_iter_nums``, ``lr``, ``sample_mult``, ``enable_beta_obs_cxt``; our
``walker2d-params`` is its ``walker-rand-params``, whose ``lr_gamma`` never acts: ``lr_milestone`` stays -1)."""


def mql_preset(cfg: RunConfig, family_preset: RunConfig) -> RunConfig:
    """``cfg`` (the family preset with MQL's sections): on a reference-sized preset, MQL's own 300-300 networks and
    the family's released settings (:data:`RELEASED`; the defaults elsewhere). ``family_preset`` (the same preset
    built for PEARL) is not read: the signature is :attr:`metarelabel.algorithms.Algorithm.preset`'s."""
    if cfg.preset not in REFERENCE_SIZED:
        return cfg
    agent = replace(cfg.agent, **NET, **RELEASED.get(cfg.env.family, {}))
    return replace(cfg, agent=agent)
