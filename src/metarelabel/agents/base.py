"""The agent protocol: what the trainer, collection, evaluation and the Python API need of a meta-RL agent.

An agent acts with a *task belief* and keeps no hidden "current task": beliefs are values that callers hold and
pass back in.

* :meth:`Agent.prior` / :meth:`Agent.infer`: the belief about ``T`` tasks before any context, and inferred from a
  context batch ``[T, N, ...]`` (PEARL: the posterior q(z | c) of its encoder; a model-based agent could adapt its
  model instead);
* :meth:`Agent.online_belief`: a belief that grows with the context of ``n`` parallel episodes, one trajectory at
  a time (the evaluation protocol and :class:`metarelabel.api.Adapter` use it);
* :meth:`Agent.act`: actions for ``n`` observations under latents sampled from a belief, with the behaviour
  distribution's log-probability and pre-tanh action (stored for importance weighting);
* :meth:`Agent.log_prob`: the log-density of stored pre-tanh actions under the agent's policy for other latents;
* :meth:`Agent.update`: one gradient step on a :class:`~metarelabel.data.types.TorchMetaBatch`;
* :meth:`Agent.full_state` / :meth:`Agent.load_full_state`: networks and optimizers for checkpoints.

Adding an agent: one file with an :class:`Agent` subclass (and its config dataclass), plus one line in
``metarelabel/algorithms.py``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import torch
from torch import nn

from metarelabel.data.types import TorchMetaBatch, TorchTransitions


class Belief(Protocol):
    """A belief about ``T`` tasks from which latents to act with are drawn."""

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """``[T, latent_dim]`` latents (one per task)."""
        ...


class OnlineBelief(Protocol):
    """A belief about the tasks of ``n`` parallel episodes that grows with their context."""

    def observe(self, context: TorchTransitions, valid: torch.Tensor) -> None:
        """Fold in ``[n, L, ...]`` context transitions; ``valid`` ``[n, L]`` masks padded steps."""
        ...

    def current(self) -> Belief:
        """The belief given everything observed so far (the prior for episodes with no context yet)."""
        ...


@dataclass(frozen=True)
class Action:
    """What :meth:`Agent.act` returns for ``n`` observations.

    Attributes:
        action: ``[n, action_dim]`` in ``[-1, 1]``.
        log_prob: ``[n]`` log-probability of ``action`` under the behaviour policy (0 when deterministic).
        pre_tanh: ``[n, action_dim]`` the action before squashing (the mean when deterministic).
    """

    action: torch.Tensor
    log_prob: torch.Tensor
    pre_tanh: torch.Tensor


class Agent(nn.Module, ABC):
    """Base class of agents. Subclasses own their networks and optimizers and nothing else (no hidden task state).

    Attributes:
        obs_dim, action_dim: the family's spaces.
        latent_dim: size of the latents :meth:`act` takes.
        device: where every module lives (decided once at the entry point).
        config_class: the dataclass of the agent's settings (the run config's ``agent`` section).
        requires: family capabilities this agent needs (``envs.base.CAPABILITIES``).
        keep_context_history, adapt_before_posterior_phase: how the trainer's collection treats this agent.
    """

    obs_dim: int
    action_dim: int
    latent_dim: int
    device: torch.device
    config_class: ClassVar[type]
    requires: ClassVar[frozenset[str]] = frozenset()
    keep_context_history: ClassVar[bool] = False
    """Collection schedule: the context (encoder) buffer keeps every collection round (MIER's pre-adaptation
    buffer); False clears a task's rows before it is collected again (PEARL)."""
    adapt_before_posterior_phase: ClassVar[bool] = False
    """Collection schedule: a posterior phase's first trajectory already acts with the belief inferred from the
    task's context buffer (MIER: phi_T from the phi0 data just collected); False starts it from the prior (PEARL)."""
    optimizer_names: ClassVar[tuple[str, ...]] = ()
    """Attributes holding the agent's optimizers; :meth:`full_state` checkpoints them."""
    adapts_at_test_time: ClassVar[bool] = False
    """The agent adapts its weights by gradient steps on a test task (MQL): the evaluation runs one task run at a
    time, calls :meth:`adapt` after the exploration trajectories and restores the weights after the run."""

    @classmethod
    def build(
        cls, obs_dim: int, action_dim: int, cfg: Any, device: torch.device, generator: torch.Generator | None = None
    ) -> Agent:
        """Construct the agent for a family's spaces (default: the constructor with the same arguments)."""
        return cls(obs_dim, action_dim, cfg, device, generator)  # type: ignore[call-arg]

    @abstractmethod
    def prior(self, n_tasks: int) -> Belief:
        """The belief about ``n_tasks`` tasks before any context."""

    @abstractmethod
    def infer(self, context: TorchTransitions) -> Belief:
        """The belief inferred from ``[T, N, ...]`` context transitions of ``T`` tasks (no gradient if under
        ``torch.no_grad``)."""

    @abstractmethod
    def online_belief(self, n: int) -> OnlineBelief:
        """An empty belief about ``n`` parallel episodes' tasks, to grow one trajectory at a time."""

    @abstractmethod
    def act(
        self,
        obs: torch.Tensor,
        z: torch.Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> Action:
        """Actions for ``obs`` ``[n, obs_dim]`` with latents ``z`` ``[n, latent_dim]`` (no gradient)."""

    @abstractmethod
    def log_prob(self, obs: torch.Tensor, z: torch.Tensor, pre_tanh: torch.Tensor) -> torch.Tensor:
        """``[n]`` log-density, under the policy with latents ``z``, of the actions ``tanh(pre_tanh)``."""

    @abstractmethod
    def update(self, batch: TorchMetaBatch, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """One gradient step on a meta-batch; returns detached scalar diagnostics (``train/...``)."""

    def full_state(self) -> dict[str, Any]:
        """Networks and optimizer states, for checkpoints: ``modules`` (the state dict) and one entry per name in
        :attr:`optimizer_names`. An agent with more state extends both methods."""
        return {"modules": self.state_dict(), **{n: getattr(self, n).state_dict() for n in self.optimizer_names}}

    def load_full_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`full_state` (an optimizer's old state is dropped first)."""
        self.load_state_dict(state["modules"])
        for n in self.optimizer_names:
            opt = getattr(self, n)
            opt.state.clear()
            opt.load_state_dict(state[n])

    def advance(self, z: torch.Tensor, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor) -> torch.Tensor:
        """The latent to act with at the next step, after ``obs`` ``[n, obs_dim]``, ``action`` and ``reward``
        ``[n]`` (context reward kind). Default: ``z`` (a latent fixed per episode); a recurrent-context agent
        (MQL) updates its history here."""
        return z

    def adapt(
        self,
        context: TorchTransitions,
        valid: torch.Tensor,
        train_data: Any,
        generator: torch.Generator | None = None,
    ) -> dict[str, float]:
        """Adapt the weights to one test task from its exploration context ``[1, L, ...]`` (``valid`` ``[1, L]``);
        ``train_data`` is the strategy's :meth:`~metarelabel.relabel.base.Relabeler.adaptation_data` or None.
        Only agents with :attr:`adapts_at_test_time`."""
        raise NotImplementedError(f"{type(self).__name__} does not adapt by gradient steps")

    def load_weights(self, state: dict[str, Any]) -> None:
        """Load only the networks of a :meth:`full_state` (for evaluation of a trained run)."""
        self.load_state_dict(state["modules"])
