"""The one registry of methods: algorithm name -> agent, relabel/transfer strategy, and their settings.

``--algo`` is the one name a user chooses. Config validation, the trainer, ``metarelabel list`` and the docs'
tables are derived from :data:`ALGORITHMS`. An algorithm's settings are its agent's config dataclass (the run
config's ``agent`` section) and its strategy's (the ``relabel`` section); a key that the chosen strategy does not
define is a config error.

Adding an algorithm is one line here, pointing at an agent (``agents/base.py``) and a strategy
(``relabel/base.py``); :func:`register_algorithm` does the same at run time, e.g. from a user's script
(``docs/extending.md``).
"""

from __future__ import annotations

import difflib
from collections.abc import Callable
from dataclasses import dataclass

from metarelabel.agents.base import Agent
from metarelabel.agents.mier import MierAgent
from metarelabel.agents.mql import MQLAgent
from metarelabel.agents.pearl import PearlAgent
from metarelabel.config.presets_mier import mier_preset
from metarelabel.config.presets_mql import mql_preset
from metarelabel.config.schema import ConfigError, RunConfig, StrategyConfig
from metarelabel.plugins import load_plugins
from metarelabel.relabel.base import Relabeler
from metarelabel.relabel.drat import (
    AIRTransfer,
    DoublyRobustTransfer,
    ImportanceSampledTransfer,
    TruncatedDoublyRobustTransfer,
    TruncatedImportanceSampledTransfer,
)
from metarelabel.relabel.hfr import HindsightForesightRelabeling
from metarelabel.relabel.hipi import HIPIRelabeling
from metarelabel.relabel.htr_ec import EpisodeClustering
from metarelabel.relabel.htr_ser import SingleEpisodeRelabeling
from metarelabel.relabel.identity import NoRelabel
from metarelabel.relabel.mql_history import HistorySampling
from metarelabel.relabel.random_task import RandomRelabeling


@dataclass(frozen=True)
class Algorithm:
    """One method of the library.

    Attributes:
        name: what ``--algo`` takes (and the run directory's middle level).
        agent: the agent class (``agents/``).
        strategy: the relabel/transfer strategy class (``relabel/``); :class:`NoRelabel` samples as PEARL.
        summary: one line for ``metarelabel list``.
        aliases: other names ``--algo`` accepts for it.
        preset: adjusts a family preset for this algorithm, ``(config with the algorithm's sections, the same
            preset as built for PEARL) -> config``; None keeps the family preset as it is.
    """

    name: str
    agent: type[Agent]
    strategy: type[Relabeler]
    summary: str
    aliases: tuple[str, ...] = ()
    preset: Callable[[RunConfig, RunConfig], RunConfig] | None = None

    @property
    def agent_config(self) -> type:
        """The dataclass of the ``agent`` section."""
        return self.agent.config_class

    @property
    def strategy_config(self) -> type[StrategyConfig]:
        """The dataclass of the ``relabel`` section."""
        return self.strategy.config_class

    @property
    def requires(self) -> frozenset[str]:
        """Family capabilities the agent and the strategy need (``reward_fn`` for a strategy that relabels)."""
        relabel = frozenset({"reward_fn"}) if getattr(self.strategy, "relabels", True) else frozenset()
        return self.agent.requires | self.strategy.requires | relabel


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm("pearl", PearlAgent, NoRelabel, "PEARL: SAC with a probabilistic context encoder (Rakelly et al.)"),
        Algorithm(
            "htr-ser",
            PearlAgent,
            SingleEpisodeRelabeling,
            "PEARL + hindsight task relabeling, Single Episode Relabeling (Packer et al.)",
            aliases=("ser",),
        ),
        Algorithm(
            "htr-ec",
            PearlAgent,
            EpisodeClustering,
            "PEARL + hindsight task relabeling, Episode Clustering (Packer et al.)",
            aliases=("ec",),
        ),
        Algorithm("drat", PearlAgent, DoublyRobustTransfer, "PEARL + doubly robust augmented transfer (Jiang et al.)"),
        Algorithm("ist", PearlAgent, ImportanceSampledTransfer, "PEARL + importance-sampled transfer (DRaT's IST)"),
        Algorithm(
            "drat-trunc",
            PearlAgent,
            TruncatedDoublyRobustTransfer,
            "DRaT with the policy weight of its target truncated at 1 (our variant; docs/drat.md)",
        ),
        Algorithm("ist-trunc", PearlAgent, TruncatedImportanceSampledTransfer, "IST with the same truncation at 1"),
        Algorithm("air", PearlAgent, AIRTransfer, "PEARL + approximate-IRL relabeling (Generalized Hindsight's AIR)"),
        Algorithm(
            "hfr",
            PearlAgent,
            HindsightForesightRelabeling,
            "PEARL + hindsight foresight relabeling at collection time (Wan et al.; relabel.utility=hfr-q|hfr-bellman)",
        ),
        Algorithm("random-relabel", PearlAgent, RandomRelabeling, "PEARL + collected paths relabelled to random tasks"),
        Algorithm("hipi", PearlAgent, HIPIRelabeling, "PEARL + HIPI per-transition task relabeling (Eysenbach et al.)"),
        Algorithm(
            "mier",
            MierAgent,
            NoRelabel,
            "MIER: model identification by gradient steps on a context, SAC on it (Mendonca et al.)",
            preset=mier_preset,
        ),
        Algorithm(
            "mql",
            MQLAgent,
            HistorySampling,
            "MQL: multi-task TD3 with a GRU history context, propensity-weighted adaptation (Fakoor et al.)",
            preset=mql_preset,
        ),
    )
}
"""Every algorithm by its name, in the order ``metarelabel list`` shows them."""


def algorithm_names(include_aliases: bool = False) -> list[str]:
    """Registered names (and their aliases), installed plugins' included (``metarelabel.plugins``)."""
    load_plugins()
    names = list(ALGORITHMS)
    if include_aliases:
        names += [alias for a in ALGORITHMS.values() for alias in a.aliases]
    return names


def get_algorithm(name: str) -> Algorithm:
    """The algorithm called ``name`` (or one of its aliases); ConfigError naming the valid ones otherwise."""
    load_plugins()
    if name in ALGORITHMS:
        return ALGORITHMS[name]
    for a in ALGORITHMS.values():
        if name in a.aliases:
            return a
    valid = algorithm_names(include_aliases=True)
    close = difflib.get_close_matches(name, valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ConfigError(f"unknown algo {name!r}{hint}; valid: {', '.join(valid)}")


def register_algorithm(algorithm: Algorithm, overwrite: bool = False) -> Algorithm:
    """Add an algorithm at run time (a user's own method, or a plugin's); ValueError if its name or an alias is
    taken. Its strategy is registered in :data:`STRATEGIES` too, under the strategy's ``name``, if none is there."""
    load_plugins()
    taken = set(algorithm_names(include_aliases=True))
    if not overwrite:
        clash = [n for n in (algorithm.name, *algorithm.aliases) if n in taken]
        if clash:
            raise ValueError(f"algorithm name(s) {clash} already registered")
    ALGORITHMS[algorithm.name] = algorithm
    name = getattr(algorithm.strategy, "name", None)
    if isinstance(name, str) and name and name not in STRATEGIES:
        STRATEGIES[name] = algorithm.strategy
    return algorithm


STRATEGIES: dict[str, type[Relabeler]] = {s.name: s for s in (NoRelabel, SingleEpisodeRelabeling, EpisodeClustering)}
"""Relabel/transfer strategy name (its class's ``name``) -> class: the building blocks an algorithm pairs with an
agent. Plugins add theirs with :func:`register_strategy`, or implicitly through :func:`register_algorithm`."""


def register_strategy(strategy: type[Relabeler], *, replace: bool = False) -> type[Relabeler]:
    """Add a strategy class to :data:`STRATEGIES` under its ``name``; returns it (usable as a class decorator).

    Raises:
        TypeError: ``strategy`` is not a :class:`Relabeler` subclass with a non-empty string ``name``.
        ValueError: the name is taken by another class (unless ``replace``).
    """
    if not (isinstance(strategy, type) and issubclass(strategy, Relabeler)):
        raise TypeError(f"a strategy must be a Relabeler subclass, got {strategy!r}")
    name = getattr(strategy, "name", None)
    if not isinstance(name, str) or not name:
        raise TypeError(f"strategy {strategy.__name__} needs a non-empty string class attribute `name`")
    load_plugins()
    if STRATEGIES.get(name, strategy) is not strategy and not replace:
        raise ValueError(f"strategy name {name!r} already registered (by {STRATEGIES[name].__name__})")
    STRATEGIES[name] = strategy
    return strategy


def get_strategy(name: str) -> type[Relabeler]:
    """The strategy class called ``name``; ConfigError naming the registered ones otherwise."""
    load_plugins()
    if name not in STRATEGIES:
        close = difflib.get_close_matches(name, list(STRATEGIES), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"unknown strategy {name!r}{hint}; valid: {', '.join(STRATEGIES)}")
    return STRATEGIES[name]
