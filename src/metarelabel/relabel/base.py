"""The relabeling layer: how a meta-batch is drawn (and possibly relabelled or transferred) for one gradient step.

A strategy is a :class:`Relabeler`. It is built with its own settings (a :class:`StrategyConfig` subclass
defined next to it) and a :class:`StrategyContext`: the replay buffers (read-only), the reward function, the
device, RNGs of its own and read-only access to the agent. Each gradient step it returns a :class:`MetaBatch`
whose rewards are recomputed with the context's reward function. Optional hooks:

* :meth:`Relabeler.observe` sees every batch of collected episodes after it was stored (Episode Clustering
  relabels at data-generation time and keeps what it derives in its own storage);
* :meth:`Relabeler.route` sees every batch of collected episodes *before* it is stored and may say which task's
  buffers receive which (relabelled) episodes instead (HFR, HIPI and random relabeling assign each collected path
  to a task at collection time); :meth:`Relabeler.collection_context` may then supply the context that the
  collection-time posterior is inferred from (HFR keeps the original paths for it);
* :meth:`Relabeler.fit` runs after every gradient step, to train a model of the strategy's own (a dynamics model,
  a value estimate); it returns diagnostics, and :meth:`state_dict` checkpoints whatever it learned.

A strategy declares what it needs of a task family in :attr:`Relabeler.requires` (names of
``envs.base.CAPABILITIES``); an algorithm whose family lacks one is refused before any work starts.

Adding a strategy: one file defining a :class:`Relabeler` subclass (and its config dataclass), plus one line in
``metarelabel/algorithms.py`` (``docs/extending.md`` has a worked example).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch

from metarelabel.config.schema import ConfigError, StrategyConfig, in_unit_interval
from metarelabel.data.replay import TaskReplay
from metarelabel.data.types import OPTIONAL_FILL, Episodes, MetaBatch, Transitions
from metarelabel.envs.base import TaskFamily

if TYPE_CHECKING:
    from metarelabel.agents.base import Agent

RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, str], np.ndarray]
"""``reward(tasks [..., task_dim], obs, action, next_obs, kind) -> [...]``: the signature of
:meth:`TaskFamily.reward`, which a learned reward model can stand in for."""


@dataclass(frozen=True)
class StrategyContext:
    """What a strategy works with. Everything here is read-only to the strategy.

    Attributes:
        family: the task family (``hindsight_task``, ``success``, spaces).
        train_tasks: ``[n_train, task_dim]`` the true train tasks (row = task id of the buffers).
        rl: the RL replay (everything collected per task).
        encoder: the encoder replay (each task's latest collection round).
        batch_size: RL transitions per task slot.
        context_size: context transitions per task slot.
        rl_reward, context_reward: reward kinds of the RL and context batches.
        reward_fn: the reward used to relabel (default ``family.reward``; a learned model may replace it).
        device: the training device (for strategies that evaluate networks).
        rng: the strategy's own numpy stream (relabel decisions, episode picks), so that a strategy that relabels
            nothing consumes exactly the randomness of ``none``.
        torch_rng: the strategy's own torch generator (on ``device``), for sampling inside its networks.
        agent: the agent being trained; read its networks under ``torch.no_grad()``, never step or modify them.
    """

    family: TaskFamily
    train_tasks: np.ndarray
    rl: TaskReplay
    encoder: TaskReplay
    batch_size: int
    context_size: int
    rl_reward: str
    context_reward: str
    reward_fn: RewardFn
    device: torch.device
    rng: np.random.Generator
    torch_rng: torch.Generator
    agent: Agent | None = None


class Relabeler(ABC):
    """Base class of relabeling and transfer strategies.

    Args:
        cfg: the ``relabel`` section of the run config: an instance of :attr:`config_class`.
        ctx: buffers, reward function, device, RNGs and the agent.
    """

    name: ClassVar[str]
    config_class: ClassVar[type[StrategyConfig]] = StrategyConfig
    """The dataclass of this strategy's settings (``relabel.<field>``)."""
    requires: ClassVar[frozenset[str]] = frozenset()
    """Family capabilities this strategy needs (``envs.base.CAPABILITIES``)."""
    relabels: ClassVar[bool] = True
    """Whether the strategy recomputes rewards with ``ctx.reward_fn``; an algorithm whose strategy does needs the
    family's ``reward_fn`` capability too (a family without a pure reward cannot be relabelled)."""

    def __init__(self, cfg: StrategyConfig, ctx: StrategyContext) -> None:
        if not isinstance(cfg, self.config_class):
            raise TypeError(f"{type(self).__name__} takes a {self.config_class.__name__}, got {type(cfg).__name__}")
        self.cfg = cfg
        self.ctx = ctx
        self.rng = ctx.rng

    def observe(self, task_ids: np.ndarray, episodes: Episodes) -> None:  # noqa: B027 - optional hook
        """Called with every batch of collected episodes after it was stored. Default: nothing."""

    def route(
        self, task_ids: np.ndarray, episodes: Episodes, iteration: int, phase: str
    ) -> tuple[np.ndarray, Episodes] | None:
        """Collection-time relabeling: called with every batch of collected episodes before it is stored.

        Args:
            task_ids: ``[n]`` the train task each episode was collected in.
            episodes: the ``n`` collected episodes (rewards of the collected task).
            iteration: the meta-training iteration collecting them.
            phase: ``initial`` (the initial pool), ``prior``, ``posterior`` (both also written to the encoder
                buffer) or ``extra`` (RL buffer only), as in oyster's ``collect_data`` calls.

        Returns:
            ``(rows [m], episodes (m))`` to store in the RL buffer (and the encoder buffer, in the phases that
            write it) *instead of* the collected ones, or None to store them as collected (default).
            :meth:`observe` still sees the collected episodes.
        """
        return None

    def collection_context(
        self, task_ids: np.ndarray, size: int, rng: np.random.Generator, reward_kind: str
    ) -> Transitions | None:
        """The context ``[len(task_ids), size, ...]`` the collection-time posterior is inferred from, drawn with
        ``rng``, or None for the encoder buffer's (default)."""
        return None

    @abstractmethod
    def sample(
        self, task_ids: np.ndarray, rng: np.random.Generator, iteration: int
    ) -> tuple[MetaBatch, dict[str, float]]:
        """Draw the meta-batch for task slots ``task_ids`` ``[T]``.

        Args:
            task_ids: ``[T]`` train task of each slot (drawn by the training loop).
            rng: PEARL's sampling stream (standard RL and context draws use it, in PEARL's order).
            iteration: current meta-training iteration.

        Returns:
            The meta-batch and scalar diagnostics (``relabel/...``).
        """

    def fit(self, batch: MetaBatch, iteration: int) -> dict[str, float]:
        """Called after every gradient step with that step's meta-batch: train the strategy's own models.

        Returns scalar diagnostics (averaged per iteration into ``progress.csv``). Default: nothing, no RNG used.
        """
        return {}

    def adaptation_data(self) -> Callable[[int], Transitions] | None:
        """For an agent that adapts by gradient steps at test time (``Agent.adapts_at_test_time``): a function that
        draws ``n`` meta-training transitions per train task, ``[n_train, n, ...]``, in the form the agent trains on
        (the strategy's own RNG). Default:
        None (the agent adapts without them, or not at all)."""
        return None

    def state_dict(self) -> dict[str, Any]:
        """Strategy state for checkpoints (default: none)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:  # noqa: B027 - optional hook
        """Restore :meth:`state_dict`."""


# --------------------------------------------------------------------------------------------- shared settings


@dataclass(frozen=True)
class RelabelProbabilityConfig(StrategyConfig):
    """Settings of strategies that relabel each task slot with a probability K."""

    k: float = 0.8
    """Relabeling probability K per task slot of a meta-batch (HTR §5.3: 0.5-0.8 work)."""
    k_anneal_iterations: int = 0
    """Anneal K linearly to 0 over this many iterations (0 = constant K; HTR §4.4)."""

    def check(self) -> None:
        in_unit_interval("k", self.k)
        if self.k_anneal_iterations < 0:
            raise ConfigError(f"k_anneal_iterations: must be >= 0, got {self.k_anneal_iterations!r}")

    def k_at(self, iteration: int) -> float:
        """The relabeling probability in effect at ``iteration`` (linear annealing to 0 if configured)."""
        if self.k_anneal_iterations <= 0:
            return self.k
        return self.k * max(0.0, 1.0 - iteration / self.k_anneal_iterations)


# --------------------------------------------------------------------------------------------- helpers


def standard_batches(
    ctx: StrategyContext, task_ids: np.ndarray, rng: np.random.Generator
) -> tuple[Transitions, Transitions]:
    """PEARL's sampling: RL batch from the RL buffer, then an independent context batch from the encoder buffer."""
    rl = ctx.rl.sample(task_ids, ctx.batch_size, rng, ctx.rl_reward)
    context = ctx.encoder.sample_context(task_ids, ctx.context_size, rng, ctx.context_reward)
    return rl, context


def relabel_rewards(ctx: StrategyContext, batch: Transitions, tasks: np.ndarray, kind: str) -> Transitions:
    """``batch`` ``[T, N, ...]`` with rewards recomputed under ``tasks`` ``[T, task_dim]`` by the reward function."""
    r = ctx.reward_fn(tasks[:, None, :], batch.obs, batch.action, batch.next_obs, kind)
    return batch.with_reward(np.asarray(r, dtype=np.float32))


def replace_slots(batch: Transitions, mask: np.ndarray, rows: Transitions) -> Transitions:
    """Replace the slots of ``batch`` ``[T, ...]`` where ``mask`` ``[T]`` holds by ``rows`` ``[mask.sum(), ...]``.

    Every field of :class:`Transitions` is replaced; an optional field given on one side only is filled with its
    "not given" value (``data/types.py::OPTIONAL_FILL``) on the other.
    """
    out: dict[str, np.ndarray | None] = {}
    for f in fields(Transitions):
        mine, theirs = getattr(batch, f.name), getattr(rows, f.name)
        if mine is None and theirs is None:
            out[f.name] = None
            continue
        if mine is None:
            mine = np.full(batch.reward.shape + theirs.shape[2:], OPTIONAL_FILL[f.name], np.float32)
        if theirs is None:
            theirs = np.full(rows.reward.shape + mine.shape[2:], OPTIONAL_FILL[f.name], np.float32)
        arr = np.array(mine, copy=True)
        arr[mask] = theirs
        out[f.name] = arr
    return Transitions(**out)  # type: ignore[arg-type]


def reward_diagnostics(
    ctx: StrategyContext, rl: Transitions, relabeled: np.ndarray, tasks: np.ndarray
) -> dict[str, float]:
    """Diagnostics of HTR's Figs. 9-10: relabelled-goal distance and where the rewarded transitions come from.

    A transition is *rewarded* when it ends inside the success region of its slot's task (``family.success``):
    that is where the sparse reward pays. Counting ``reward != 0`` instead would count every transition on
    families whose sparse reward carries a survive bonus or a control cost (ant-goal-semicircle, wheeled-goal,
    sparse cheetah-vel), and every transition of a dense RL reward.
    """
    rewarded = np.asarray(ctx.family.success(tasks[:, None, :], rl.obs, rl.action, rl.next_obs), bool)
    n_hind = float(rewarded[relabeled].sum())
    n_true = float(rewarded[~relabeled].sum())
    total = n_hind + n_true
    out = {
        "relabel/fraction": float(relabeled.mean()),
        "relabel/success_hindsight": n_hind / rewarded.size,
        "relabel/success_true": n_true / rewarded.size,
        "relabel/hindsight_success_share": n_hind / total if total > 0 else 0.0,
    }
    # the goal's distance from the origin: on a goal-and-dynamics family, of the goal coordinates only
    goal = tasks[relabeled][:, : getattr(ctx.family, "goal_dim", tasks.shape[-1])]
    out["relabel/task_distance"] = float(np.linalg.norm(goal, axis=-1).mean()) if relabeled.any() else float("nan")
    return out
