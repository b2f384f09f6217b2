"""Relabeling and transfer strategies: the contract is in ``relabel/base.py``, the names in ``algorithms.py``."""

from metarelabel.relabel.base import (
    Relabeler,
    RelabelProbabilityConfig,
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
