"""Relabeling strategies by name. Adding one = one module + one line here."""

from __future__ import annotations

import difflib

import numpy as np

from metarelabel.config import RelabelConfig
from metarelabel.relabel.base import Relabeler, ReplayView
from metarelabel.relabel.htr_ec import EpisodeClustering
from metarelabel.relabel.htr_ser import SingleEpisodeRelabeling
from metarelabel.relabel.identity import NoRelabel

STRATEGIES: dict[str, type[Relabeler]] = {
    "none": NoRelabel,
    "htr-ser": SingleEpisodeRelabeling,
    "htr-ec": EpisodeClustering,
}

ALIASES: dict[str, str] = {"identity": "none", "pearl": "none", "ser": "htr-ser", "ec": "htr-ec"}


def canonical(name: str) -> str:
    """The registered name of ``name`` (resolving aliases); ValueError listing the valid names if unknown."""
    name = ALIASES.get(name, name)
    if name not in STRATEGIES:
        valid = sorted([*STRATEGIES, *ALIASES])
        close = difflib.get_close_matches(name, valid, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown relabel strategy {name!r}{hint}; valid: {', '.join(valid)}")
    return name


def make_relabeler(cfg: RelabelConfig, view: ReplayView, rng: np.random.Generator) -> Relabeler:
    return STRATEGIES[canonical(cfg.strategy)](cfg, view, rng)
