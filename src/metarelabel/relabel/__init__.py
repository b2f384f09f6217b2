"""Relabeling strategies: see ``relabel/base.py`` for the contract and ``relabel/registry.py`` for the names."""

from metarelabel.relabel.base import MetaBatch, Relabeler, ReplayView
from metarelabel.relabel.registry import ALIASES, STRATEGIES, canonical, make_relabeler

__all__ = ["ALIASES", "STRATEGIES", "MetaBatch", "Relabeler", "ReplayView", "canonical", "make_relabeler"]
