"""Relabeling and transfer strategies: ``relabel/base.py`` holds the contract; ``metarelabel/algorithms.py`` the names."""

from metarelabel.relabel.base import (
    RelabelProbabilityConfig,
    Relabeler,
    RewardFn,
    StrategyContext,
    relabel_rewards,
    replace_slots,
    reward_diagnostics,
    standard_batches,
)
from metarelabel.relabel.htr_ec import ECConfig, EpisodeClustering
from metarelabel.relabel.htr_ser import SERConfig, SingleEpisodeRelabeling
from metarelabel.relabel.identity import NoRelabel

__all__ = [
    "ECConfig",
    "EpisodeClustering",
    "NoRelabel",
    "RelabelProbabilityConfig",
    "Relabeler",
    "RewardFn",
    "SERConfig",
    "SingleEpisodeRelabeling",
    "StrategyContext",
    "relabel_rewards",
    "replace_slots",
    "reward_diagnostics",
    "standard_batches",
]
