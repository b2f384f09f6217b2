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
from dataclasses import dataclass

from metarelabel.agents.base import Agent
from metarelabel.agents.pearl import PearlAgent
from metarelabel.config.schema import ConfigError, StrategyConfig
from metarelabel.relabel.base import Relabeler
from metarelabel.relabel.drat import AIRTransfer, DoublyRobustTransfer, ImportanceSampledTransfer
from metarelabel.relabel.htr_ec import EpisodeClustering
from metarelabel.relabel.htr_ser import SingleEpisodeRelabeling
from metarelabel.relabel.identity import NoRelabel


@dataclass(frozen=True)
class Algorithm:
    """One method of the library.

    Attributes:
        name: what ``--algo`` takes (and the run directory's middle level).
        agent: the agent class (``agents/``).
        strategy: the relabel/transfer strategy class (``relabel/``); :class:`NoRelabel` samples as PEARL.
        summary: one line for ``metarelabel list``.
        aliases: other names ``--algo`` accepts for it.
    """

    name: str
    agent: type[Agent]
    strategy: type[Relabeler]
    summary: str
    aliases: tuple[str, ...] = ()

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
        """Family capabilities the agent and the strategy need."""
        return self.agent.requires | self.strategy.requires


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
        Algorithm("air", PearlAgent, AIRTransfer, "PEARL + approximate-IRL relabeling (Generalized Hindsight's AIR)"),
    )
}
"""Every algorithm by its name, in the order ``metarelabel list`` shows them."""


def algorithm_names(include_aliases: bool = False) -> list[str]:
    """Registered names (and their aliases)."""
    names = list(ALGORITHMS)
    if include_aliases:
        names += [alias for a in ALGORITHMS.values() for alias in a.aliases]
    return names


def get_algorithm(name: str) -> Algorithm:
    """The algorithm called ``name`` (or one of its aliases); ConfigError naming the valid ones otherwise."""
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
    """Add an algorithm at run time (a user's own method); ValueError if its name or an alias is taken."""
    taken = set(algorithm_names(include_aliases=True))
    if not overwrite:
        clash = [n for n in (algorithm.name, *algorithm.aliases) if n in taken]
        if clash:
            raise ValueError(f"algorithm name(s) {clash} already registered")
    ALGORITHMS[algorithm.name] = algorithm
    return algorithm
