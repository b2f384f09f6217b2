"""DRaT, IST and AIR: moving informative trajectories between train tasks (Jiang et al. 2023; Li et al. 2020).

All three share one pipeline (``docs/drat.md``; REFERENCE Part B §2 and §4):

1. **Select** (every ``relabel.select_every`` gradient steps): one whole stored trajectory per train task is a
   candidate. Its discounted return is recomputed under every train task's reward (the RL batch's reward kind).
   AIR assigns each candidate to the task ``j != i`` where its return has the highest percentile among the
   candidates and a FIFO cache of recent candidates' returns (ties: higher return, then uniformly at random). On a
   family whose reward is the same for every task (dynamics only), every target instead receives the ``top_k``
   highest-return candidates of the other tasks, without relabelling (``relabel.selection``).
2. **Mix** (every gradient step): a slot whose task ``j`` received trajectories has ``relabel.mix_ratio`` of its RL
   batch replaced by transitions drawn uniformly from them, with rewards relabelled to ``r_j``. Its context stays
   its own task's data, as PEARL's.
3. **Target**: the transferred rows carry ``bootstrap`` = the value that replaces ``V_target(s', z)`` in the
   critic's target ``reward_scale * r_j + gamma (1 - done) bootstrap``:

   * ``drat``: the doubly robust estimate computed backward along each whole trajectory (Eq. 5),
     ``V~(s_t) = Vbar(s_t) + rho_pi(t) [c r_j(t) + gamma rho_d(t) (1 - done_t) V~(s_{t+1}) - Qbar(s_t, a_t)]``
     with ``Vbar`` the target V-net, ``Qbar`` the min of the twin Q, ``c`` the reward scale, all under
     ``z_j ~ q(z | c_j)`` inferred from the slot's own context; ``V~`` after the last step is ``Vbar(s_T)`` after a
     time-limit cut (the done flag zeroes it after a true terminal);
   * ``ist``: plain per-step importance sampling, ``V~(s_t) = rho_pi(t) [c r_j(t) + gamma rho_d(t) (1 - done_t)
     V~(s_{t+1})]``, with the same tail and weights;
   * ``air``: no correction (PEARL's own target on relabelled rewards).

   ``rho_pi(t) = pi(a_t | s_t, z_j) / mu(a_t | s_t)``, in log space from the stored behaviour log-probability (or
   re-evaluated under the current policy with the source task's latent, ``relabel.behaviour``), the log clamped to
   ``[log_ratio_min, log_ratio_max]``; untruncated by default, as the paper; ``relabel.rho_pi_max`` truncates it
   (``drat-trunc`` / ``ist-trunc``: at 1, our variant).
   ``rho_d(t) = max(p_psi^j(s_{t+1} | s_t, a_t) / N(s_{t+1}; s_{t+1}, sigma), rho_d^l)`` from the learned
   dynamics model (``models/dynamics.py``), whose ``sigma`` is by default the model's own predicted standard
   deviation, so that ``rho_d = exp(-0.5 ||(s' - mu_j) / sigma_j||^2 / d)`` (the log divided by the state size
   ``d`` with ``relabel.ratio_per_dim``). ``relabel.dynamics_ratio=heads`` puts the source task's own head
   ``p_psi^i(s_{t+1} | s_t, a_t)`` in the denominator instead, and ``relabel.rho_d_max`` caps the floored weight.
   The floor ``rho_d^l`` is re-estimated once per iteration (epoch) as the mean of Eq. 10's ``rho_var`` over the
   previous epoch's transferred transitions, each clipped to ``[0, 1]``.

The dynamics model is trained in :meth:`TrajectoryTransfer.fit`, one NLL step per gradient step on the meta-batch
tasks' own transitions, with every ``model_holdout_every``-th stored episode held out for its NLL diagnostic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import torch

from metarelabel.config.schema import ConfigError, StrategyConfig, in_unit_interval, positive
from metarelabel.data.types import MetaBatch, Transitions
from metarelabel.models.dynamics import TaskDynamicsModel
from metarelabel.relabel.base import Relabeler, StrategyContext, standard_batches

Target = Literal["dr", "is", "td"]

# ----------------------------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class TransferConfig(StrategyConfig):
    """Trajectory selection and mixing, shared by AIR, IST and DRaT."""

    selection: Literal["auto", "air", "top_return"] = "auto"
    """How targets get trajectories: ``air`` (highest percentile of the relabelled return, among the candidates
    and the cache), ``top_return`` (each target gets the ``top_k`` highest-return trajectories of the other tasks,
    no relabelling; DRaT's rule for families whose tasks share one reward), ``auto`` (``top_return`` when every
    reward kind of the first candidates is the same under every train task, else ``air``)."""
    select_every: int = 1
    """Gradient steps between two selections (1: a fresh candidate set per step, the paper's cost analysis)."""
    air_cache_size: int = 500
    """Return vectors of past candidates kept as AIR's reference set (Generalized Hindsight's ``--cache`` 500)."""
    top_k: int = 1
    """Trajectories per target under ``top_return``."""
    mix_ratio: float = 0.5
    """Share of a receiving slot's RL batch replaced by transferred transitions (the paper gives none)."""

    def check(self) -> None:
        if self.selection not in ("auto", "air", "top_return"):
            raise ConfigError(f"selection: must be auto, air or top_return, got {self.selection!r}")
        for name in ("select_every", "air_cache_size", "top_k"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{name}: must be an integer >= 1, got {v!r}")
        in_unit_interval("mix_ratio", self.mix_ratio)


@dataclass(frozen=True)
class DRaTConfig(TransferConfig):
    """DRaT's and IST's settings: the importance weights, the dynamics model."""

    dynamics_ratio: Literal["paper", "heads"] = "paper"
    """The dynamics ratio's denominator: ``paper``, the constant ``N(s'; s', sigma)`` of Alg. 1 (the source task
    "rates its own transition highly"); ``heads``, the source task's own model head ``p_psi^i(s' | s, a)``, the
    ratio ``p_psi^j / p_psi^i`` that the paper calls the straightforward estimate (about 1 where the two tasks'
    dynamics agree; pair it with ``rho_d_max``, since it is unbounded where ``p_psi^i`` is poor)."""
    sigma: float | None = None
    """Std of the Gaussian ``N(s'; s', sigma)`` in the ``paper`` ratio's denominator; None: the model's own predicted
    std per state dimension (the ratio is then at most 1). Only with ``dynamics_ratio = paper``."""
    rho_d_max: float | None = None
    """Upper bound of the floored dynamics weight, ``rho_d <- min(max(rho_d, rho_d^l), rho_d_max)``; None: only the
    numerical clamp. The paper's interval ``[rho_var, rho_d]`` puts the best weight at or below the true ratio."""
    ratio_per_dim: bool = True
    """Divide the dynamics log-ratio by the state size (a per-dimension geometric mean; False: the raw product)."""
    log_ratio_min: float = -20.0
    """Lower clamp of log rho_pi and log rho_d (numerical safety; the clip rate is logged)."""
    log_ratio_max: float = math.log(10.0)
    """Upper clamp of log rho_pi and log rho_d (numerical safety)."""
    rho_pi_max: float | None = None
    """Truncation of the policy weight used in the target, rho_pi <- min(rho_pi, rho_pi_max) (as Retrace's c);
    None: untruncated, the paper's estimator (only the numerical clamp). ``drat-trunc`` sets 1: docs/drat.md has
    the measurement behind it."""
    behaviour: Literal["stored", "current"] = "stored"
    """mu(a|s): the log-probability stored at collection (the true behaviour policy), or the current policy
    re-evaluated with a latent inferred from the source task's context (Alg. 1's literal pi_theta(a|s, z_i))."""
    rho_d_floor_init: float = 0.0
    """rho_d^l before the first epoch estimate."""
    model_hidden: tuple[int, ...] = (200, 200)
    """Hidden widths of the dynamics model's shared trunk."""
    model_lr: float = 1e-3
    """Adam learning rate of the dynamics model."""
    model_batch_size: int = 128
    """Own-task transitions per meta-batch slot in each dynamics-model step."""
    model_holdout_every: int = 10
    """Every n-th stored episode of a task (by serial number) is never trained on and gives the held-out NLL."""

    def check(self) -> None:
        super().check()
        if self.dynamics_ratio not in ("paper", "heads"):
            raise ConfigError(f"dynamics_ratio: must be paper or heads, got {self.dynamics_ratio!r}")
        positive("sigma", self.sigma)
        if self.sigma is not None and self.dynamics_ratio != "paper":
            raise ConfigError(
                f"sigma: only the paper dynamics ratio has a sigma; dynamics_ratio is {self.dynamics_ratio!r}, "
                f"so set sigma = None (got {self.sigma!r})"
            )
        positive("rho_d_max", self.rho_d_max)
        if not self.log_ratio_min < 0.0 <= self.log_ratio_max:
            raise ConfigError(
                f"log_ratio_min, log_ratio_max: need log_ratio_min < 0 <= log_ratio_max, got "
                f"{self.log_ratio_min!r}, {self.log_ratio_max!r}"
            )
        positive("rho_pi_max", self.rho_pi_max)
        if self.behaviour not in ("stored", "current"):
            raise ConfigError(f"behaviour: must be stored or current, got {self.behaviour!r}")
        in_unit_interval("rho_d_floor_init", self.rho_d_floor_init)
        for i, h in enumerate(self.model_hidden):
            positive(f"model_hidden[{i}]", h)
        positive("model_lr", self.model_lr)
        for name in ("model_batch_size", "model_holdout_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}: must be >= 1, got {getattr(self, name)!r}")


# ----------------------------------------------------------------------------------------------- pure parts


def discounted_returns(rewards: np.ndarray, valid: np.ndarray, gamma: float) -> np.ndarray:
    """``[...]`` sum over the last axis of ``gamma^t * rewards[..., t]`` over valid steps (``valid`` broadcasts)."""
    disc = gamma ** np.arange(rewards.shape[-1])
    return (np.asarray(rewards, np.float64) * valid * disc).sum(-1)


def air_assign(
    cand: np.ndarray, source: np.ndarray, reference: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """AIR's rule: each candidate goes to the task other than its own where it ranks highest.

    Args:
        cand: ``[C, N]`` relabelled return of each candidate under each of the ``N`` tasks.
        source: ``[C]`` the task each candidate was collected in (never its target).
        reference: ``[M, N]`` returns of the reference set (the candidates and the cache).
        rng: breaks exact ties of percentile and return uniformly.

    Returns:
        ``(target [C], percentile [C, N])`` with ``percentile[c, j]`` the share of the reference set whose return
        under ``j`` is strictly below the candidate's.
    """
    pct = (reference[None, :, :] < cand[:, None, :]).mean(1)  # [C, N]
    own = np.arange(cand.shape[1])[None, :] == source[:, None]
    p = np.where(own, -np.inf, pct)
    best = p == p.max(1, keepdims=True)
    r = np.where(best, cand, -np.inf)
    best &= r == r.max(1, keepdims=True)
    u = np.where(best, rng.random(best.shape), -1.0)
    return u.argmax(1), pct


def top_return_assign(returns: np.ndarray, source: np.ndarray, n_tasks: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """DRaT's rule where tasks share their reward: every task gets the ``k`` highest-return candidates of the others.

    Args:
        returns: ``[C]`` each candidate's return.
        source: ``[C]`` its task.
        n_tasks: number of target tasks ``N``.
        k: trajectories per target.

    Returns:
        ``(candidate [N * k'], target [N * k'])`` pairs, ``k' = min(k, number of candidates of other tasks)``.
    """
    order = np.argsort(-returns, kind="stable")[: k + 1]  # enough to drop a target's own candidate
    others = source[order][None, :] != np.arange(n_tasks)[:, None]  # [N, k + 1]
    rank = np.cumsum(others, 1)
    take = others & (rank <= k)
    tgt, pos = np.nonzero(take)
    return order[pos], tgt


def policy_log_ratio(
    target_log_prob: torch.Tensor, behaviour_log_prob: torch.Tensor, lo: float, hi: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``log pi - log mu`` clamped to ``[lo, hi]``, and the masks where the lower and the upper clamp acted."""
    raw = target_log_prob - behaviour_log_prob
    return raw.clamp(lo, hi), raw < lo, raw > hi


def dynamics_log_ratio(
    log_p: torch.Tensor,
    model_log_std: torch.Tensor,
    next_obs: torch.Tensor,
    sigma: float | None,
    per_dim: bool,
    log_p_source: torch.Tensor | None = None,
) -> torch.Tensor:
    """``log p_psi^j(s' | s, a) - log N(s'; s', sigma)`` ``[...]`` (``/ d`` with ``per_dim``).

    ``N(s'; s', sigma)`` evaluated at its own mean is the constant ``(2 pi sigma^2)^(-d/2)``; with ``sigma=None``
    it takes the model's predicted std per dimension ``model_log_std`` ``[..., d]``, so that the ratio is
    ``exp(-0.5 ||(s' - mu) / sigma_psi||^2)``. Given ``log_p_source`` (``log p_psi^i(s' | s, a)`` of the source
    task's head), the denominator is that instead: ``log p_psi^j - log p_psi^i``.
    """
    d = next_obs.shape[-1]
    if log_p_source is not None:
        denom = log_p_source
    elif sigma is None:
        denom = (-model_log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    else:
        denom = torch.full_like(log_p, -d * (math.log(sigma) + 0.5 * math.log(2 * math.pi)))
    out = log_p - denom
    return out / d if per_dim else out


def backward_targets(
    target: Target,
    v_s: torch.Tensor,
    q_sa: torch.Tensor,
    tail: torch.Tensor,
    reward: torch.Tensor,
    rho_pi: torch.Tensor,
    rho_d: torch.Tensor,
    done: torch.Tensor,
    valid: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """The DR (Eq. 5) or IS estimate along ``P`` padded trajectories, computed backward from their last step.

    Args:
        target: ``"dr"`` or ``"is"``.
        v_s: ``[P, L]`` ``Vbar(s_t)``.
        q_sa: ``[P, L]`` ``Qbar(s_t, a_t)``.
        tail: ``[P]`` the value after the last valid step (``Vbar(s_T)`` after a time-limit cut).
        reward: ``[P, L]`` the scaled target-task reward ``c r_j``.
        rho_pi, rho_d: ``[P, L]`` policy and dynamics weights of each step.
        done: ``[P, L]`` 1 at a true terminal (no bootstrap through it).
        valid: ``[P, L]`` bool prefix mask of the real steps.
        gamma: discount.

    Returns:
        ``[P, L + 1]``: column ``t`` is ``V~(s_t)``; from the last valid step on it holds ``tail``, so that column
        ``t + 1`` is the bootstrap of step ``t`` everywhere.
    """
    p, length = reward.shape
    out = torch.empty(p, length + 1, dtype=reward.dtype, device=reward.device)
    cur = tail
    out[:, length] = cur
    for t in range(length - 1, -1, -1):
        nxt = gamma * rho_d[:, t] * (1.0 - done[:, t]) * cur
        if target == "dr":
            new = v_s[:, t] + rho_pi[:, t] * (reward[:, t] + nxt - q_sa[:, t])
        else:
            new = rho_pi[:, t] * (reward[:, t] + nxt)
        cur = torch.where(valid[:, t], new, cur)
        out[:, t] = cur
    return out


def rho_var(
    rho_pi: torch.Tensor, v_s: torch.Tensor, v_next: torch.Tensor, v_tilde_next: torch.Tensor, gamma: float
) -> torch.Tensor:
    """Eq. 10 with the target V-net in place of the true values: ``(rho_pi gamma V(s') - V(s)) / (gamma rho_pi
    V~(s'))``."""
    return (rho_pi * gamma * v_next - v_s) / (gamma * rho_pi * v_tilde_next)


def floor_statistics(
    rv: torch.Tensor, v_tilde_next: torch.Tensor, valid: torch.Tensor, done: torch.Tensor, eps: float = 1e-6
) -> tuple[float, int]:
    """Sum and count of the ``rho_var`` values that enter the epoch's floor ``rho_d^l`` (their mean).

    Kept: valid, non-terminal steps with a finite ``rho_var`` and ``|V~(s_{t+1})| > eps`` (Eq. 10 divides by it);
    each value is clipped to ``[0, 1]`` (a dynamics weight is non-negative, and the model ratio is at most 1).
    """
    use = valid & (done < 0.5) & torch.isfinite(rv) & (v_tilde_next.abs() > eps)
    return float(rv[use].clamp(0.0, 1.0).sum()), int(use.sum())


# ----------------------------------------------------------------------------------------------- the strategy


@dataclass
class Selection:
    """The transferred trajectories: ``M`` padded trajectories ``[M, L]`` and who gets them."""

    batch: Transitions
    """Rewards already relabelled to the target task (the RL batch's kind, unscaled)."""
    valid: np.ndarray
    source: np.ndarray
    target: np.ndarray
    mc: np.ndarray
    """``[n_train]`` scaled discounted return of a recent own episode of each target (NaN where not drawn)."""


class TrajectoryTransfer(Relabeler):
    """The shared pipeline (see the module docstring); subclasses fix the value target."""

    target_kind: ClassVar[Target] = "td"
    config_class: ClassVar[type[StrategyConfig]] = TransferConfig
    requires = frozenset({"reward_fn"})
    cfg: TransferConfig

    DIAG_KEYS: ClassVar[tuple[str, ...]] = (
        "relabel/n_transferred",
        "relabel/transfer_share",
        "relabel/air_percentile",
        "relabel/selection_top_return",
    )

    def __init__(self, cfg: StrategyConfig, ctx: StrategyContext) -> None:
        super().__init__(cfg, ctx)
        n = len(ctx.train_tasks)
        self.n_tasks = n
        self.cache = np.zeros((0, n))
        self.shared_reward: bool | None = None
        self.selection: Selection | None = None
        self.steps = 0
        self.epoch = -1
        self.gamma = float(getattr(getattr(ctx.agent, "cfg", None), "discount", 0.99))
        self.reward_scale = float(getattr(getattr(ctx.agent, "cfg", None), "reward_scale", 1.0))

    # ------------------------------------------------------------------ selection

    def _rewards_under(self, batch: Transitions, tasks: np.ndarray, kind: str) -> np.ndarray:
        """``[C, N, L]`` reward of each candidate step under each of ``tasks`` ``[N, task_dim]`` (chunked)."""
        c, length = batch.reward.shape
        n = tasks.shape[0]
        chunk = max(1, int(2e7 // max(1, c * length * max(batch.obs.shape[-1], 1))))
        out = np.empty((c, n, length), np.float32)
        for lo in range(0, n, chunk):
            t = tasks[None, lo : lo + chunk, None, :]
            out[:, lo : lo + chunk] = self.ctx.reward_fn(
                t, batch.obs[:, None], batch.action[:, None], batch.next_obs[:, None], kind
            )
        return out

    def _select(self) -> Selection | None:
        v = self.ctx
        have = np.flatnonzero(v.rl.episode_counts > 0)
        if have.size < 2:
            return None
        batch, valid = v.rl.sample_episodes(have, self.rng, v.rl_reward, max_len=v.family.horizon)
        tasks = v.train_tasks
        if self.shared_reward is None:
            self.shared_reward = all(
                np.allclose(r, r[:, :1]) for r in (self._rewards_under(batch, tasks, k) for k in v.family.reward_kinds)
            )
        mode = self.cfg.selection
        top = mode == "top_return" or (mode == "auto" and self.shared_reward)
        pct_mean = float("nan")
        if top:  # one reward for every task: the own return ranks, and the stored reward is the target's
            own = discounted_returns(batch.reward, valid, self.gamma)
            cand, tgt = top_return_assign(own, have, self.n_tasks, self.cfg.top_k)
            relabelled = batch.reward[cand]
            if not self.shared_reward:  # forced top_return on a family whose tasks differ: relabel anyway
                rew = self._rewards_under(batch, tasks, v.rl_reward)
                relabelled = rew[cand, tgt]
        else:
            rew = self._rewards_under(batch, tasks, v.rl_reward)  # [C, N, L]
            returns = discounted_returns(rew, valid[:, None, :], self.gamma)  # [C, N]
            reference = np.concatenate([returns, self.cache], 0)
            tgt, pct = air_assign(returns, have, reference, self.rng)
            cand = np.arange(have.size)
            pct_mean = float(pct[cand, tgt].mean())
            self.cache = np.concatenate([returns, self.cache], 0)[: self.cfg.air_cache_size]
            relabelled = rew[cand, tgt]
        self._last_select_info = {"relabel/air_percentile": pct_mean, "relabel/selection_top_return": float(top)}
        sel_batch = Transitions(
            obs=batch.obs[cand],
            action=batch.action[cand],
            reward=relabelled * valid[cand],
            next_obs=batch.next_obs[cand],
            terminated=batch.terminated[cand],
            truncated=batch.truncated[cand],
            log_prob=batch.log_prob[cand],
            pre_tanh=batch.pre_tanh[cand],
        )
        # a recent own episode of every receiving task: the Monte-Carlo reference of the value-error diagnostic
        mc = np.full(self.n_tasks, np.nan)
        recv = np.unique(tgt)
        if recv.size:
            own_eps, own_valid = v.encoder.sample_episodes(recv, self.rng, v.rl_reward, max_len=v.family.horizon)
            mc[recv] = self.reward_scale * discounted_returns(own_eps.reward, own_valid, self.gamma)
        return Selection(sel_batch, valid[cand], have[cand], tgt, mc)

    # ------------------------------------------------------------------ the value target (subclasses)

    def _bootstrap(
        self, slots: np.ndarray, traj: np.ndarray, task_ids: np.ndarray, context: Transitions
    ) -> tuple[np.ndarray | None, dict[str, float]]:
        """``[P, L]`` value replacing ``V_target(s', z)`` for step ``t`` of pair ``p`` (slot ``slots[p]`` receives
        trajectory ``traj[p]``), or None: PEARL's own target."""
        return None, {}

    def _new_epoch(self, iteration: int) -> dict[str, float]:
        return {}

    # ------------------------------------------------------------------ sampling

    def sample(
        self, task_ids: np.ndarray, rng: np.random.Generator, iteration: int
    ) -> tuple[MetaBatch, dict[str, float]]:
        v = self.ctx
        rl, ctx = standard_batches(v, task_ids, rng)
        info: dict[str, float] = dict.fromkeys(self.DIAG_KEYS, float("nan"))
        if iteration != self.epoch:
            info.update(self._new_epoch(iteration))
            self.epoch = iteration
        if self.selection is None or self.steps % self.cfg.select_every == 0:
            self._last_select_info = {}
            self.selection = self._select()
            info.update(self._last_select_info)
        self.steps += 1
        sel = self.selection
        relabeled = np.zeros(len(task_ids), dtype=bool)
        tasks = v.train_tasks[task_ids]
        if sel is None:
            info["relabel/n_transferred"] = 0.0
            info["relabel/transfer_share"] = 0.0
            return MetaBatch(task_ids, tasks, relabeled, rl, ctx), info
        # (slot, trajectory) pairs: every trajectory targeted at the slot's task
        order = np.argsort(sel.target, kind="stable")
        counts = np.bincount(sel.target, minlength=self.n_tasks)
        starts = np.cumsum(counts) - counts
        per_slot = counts[task_ids]
        slots = np.repeat(np.arange(len(task_ids)), per_slot)
        within = np.arange(slots.size) - np.repeat(np.cumsum(per_slot) - per_slot, per_slot)
        traj = order[starts[task_ids][slots] + within]
        info["relabel/n_transferred"] = float(sel.target.size)
        n_mix = int(round(self.cfg.mix_ratio * v.batch_size))
        receiving = np.flatnonzero(per_slot > 0)
        info["relabel/transfer_share"] = receiving.size * n_mix / (len(task_ids) * v.batch_size)
        if receiving.size == 0 or n_mix == 0:
            return MetaBatch(task_ids, tasks, relabeled, rl, ctx), info
        boot, extra = self._bootstrap(slots, traj, task_ids, ctx)
        info.update(extra)
        # n_mix rows per receiving slot, uniform over the valid steps of the slot's trajectories
        lengths = sel.valid[traj].sum(1)  # [P]
        steps_per_slot = np.bincount(slots, weights=lengths, minlength=len(task_ids)).astype(np.int64)
        first_pair = np.cumsum(per_slot) - per_slot
        u = (self.rng.random((receiving.size, n_mix)) * steps_per_slot[receiving, None]).astype(np.int64)
        # locate step u among the slot's pairs (cumulative lengths)
        cum = np.cumsum(lengths)
        base = np.where(first_pair > 0, cum[np.maximum(first_pair - 1, 0)], 0)
        flat = u + base[receiving, None]  # position in the concatenation of all pairs' valid steps
        pair = np.searchsorted(cum, flat, side="right")
        step = flat - np.where(pair > 0, cum[np.maximum(pair - 1, 0)], 0)
        m = traj[pair]
        b = sel.batch
        rows = {
            "obs": b.obs[m, step],
            "action": b.action[m, step],
            "reward": b.reward[m, step],
            "next_obs": b.next_obs[m, step],
            "terminated": b.terminated[m, step],
            "truncated": b.truncated[m, step],
            "log_prob": b.log_prob[m, step],
            "pre_tanh": b.pre_tanh[m, step],
        }
        out = {name: np.array(getattr(rl, name), copy=True) for name in rows}
        for name, val in rows.items():
            out[name][receiving, :n_mix] = val
        bootstrap = None
        if boot is not None:
            bootstrap = np.full(rl.reward.shape, np.nan, np.float32)
            bootstrap[receiving, :n_mix] = boot[pair, step + 1]
        rl = Transitions(**out, weight=rl.weight, bootstrap=bootstrap)
        return MetaBatch(task_ids, tasks, relabeled, rl, ctx), info

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        sel = self.selection
        return {
            "cache": self.cache.copy(),
            "shared_reward": self.shared_reward,
            "steps": self.steps,
            "epoch": self.epoch,
            "selection": None
            if sel is None
            else {
                "batch": {k: np.array(getattr(sel.batch, k)) for k in _SEL_FIELDS},
                "valid": sel.valid.copy(),
                "source": sel.source.copy(),
                "target": sel.target.copy(),
                "mc": sel.mc.copy(),
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.cache = np.asarray(state["cache"], dtype=np.float64).copy()
        self.shared_reward = state["shared_reward"]
        self.steps = int(state["steps"])
        self.epoch = int(state["epoch"])
        s = state["selection"]
        self.selection = (
            None
            if s is None
            else Selection(
                Transitions(**{k: np.asarray(s["batch"][k]).copy() for k in _SEL_FIELDS}),
                np.asarray(s["valid"], bool).copy(),
                np.asarray(s["source"], np.int64).copy(),
                np.asarray(s["target"], np.int64).copy(),
                np.asarray(s["mc"], np.float64).copy(),
            )
        )


_SEL_FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh")


class AIRTransfer(TrajectoryTransfer):
    """AIR on PEARL: the selected trajectories, relabelled, trained with PEARL's own target (no correction)."""

    name = "air"
    target_kind = "td"
    config_class = TransferConfig


class DoublyRobustTransfer(TrajectoryTransfer):
    """DRaT: the transferred transitions bootstrap from the doubly robust estimate (Eq. 5)."""

    name = "drat"
    target_kind: ClassVar[Target] = "dr"
    config_class = DRaTConfig
    cfg: DRaTConfig

    DIAG_KEYS = (
        *TrajectoryTransfer.DIAG_KEYS,
        "relabel/rho_pi_mean",
        "relabel/rho_pi_clip_low",
        "relabel/rho_pi_clip_high",
        "relabel/rho_pi_truncated",
        "relabel/rho_d_mean",
        "relabel/rho_d_floored",
        "relabel/rho_d_clip",
        "relabel/rho_d_capped",
        "relabel/rho_d_floor",
        "relabel/value_error_dr",
        "relabel/value_error_v",
        "relabel/model_nll",
        "relabel/model_nll_heldout",
        "relabel/model_nll_heldout_max",
    )

    def __init__(self, cfg: StrategyConfig, ctx: StrategyContext) -> None:
        super().__init__(cfg, ctx)
        fam = ctx.family
        gen = torch.Generator().manual_seed(int(self.rng.integers(2**62)))  # CPU init, then moved to the device
        self.model = TaskDynamicsModel(
            self.n_tasks, fam.obs_dim, fam.action_dim, self.cfg.model_hidden, self.cfg.model_lr, ctx.device, gen
        )
        self.floor = float(self.cfg.rho_d_floor_init)
        self.var_sum, self.var_count = 0.0, 0
        self.heldout_nll = np.full(self.n_tasks, np.nan)

    # ------------------------------------------------------------------ epoch: the floor and the held-out NLL

    def _new_epoch(self, iteration: int) -> dict[str, float]:
        if self.var_count > 0:
            self.floor = self.var_sum / self.var_count
        self.var_sum, self.var_count = 0.0, 0
        info = {"relabel/rho_d_floor": self.floor}
        if self.model.steps > 0:
            self.heldout_nll = self._heldout_nll()
            if np.isfinite(self.heldout_nll).any():
                info["relabel/model_nll_heldout"] = float(np.nanmean(self.heldout_nll))
                info["relabel/model_nll_heldout_max"] = float(np.nanmax(self.heldout_nll))
        return info

    def _own_rows(self, task_ids: np.ndarray, n: int, heldout: bool) -> tuple[Transitions, np.ndarray]:
        v = self.ctx
        slots = v.rl.sample_indices(task_ids, n, self.rng)
        tr = v.rl.gather(task_ids, slots, v.rl_reward)
        held = v.rl.gather_field("ep_id", task_ids, slots) % self.cfg.model_holdout_every == 0
        return tr, held if heldout else ~held

    def _heldout_nll(self) -> np.ndarray:
        have = np.flatnonzero(self.ctx.rl.sizes > 0)
        out = np.full(self.n_tasks, np.nan)
        if have.size == 0:
            return out
        tr, mask = self._own_rows(have, 4 * self.cfg.model_batch_size, heldout=True)
        d = self.ctx.device
        nll = self.model.per_task_nll(
            torch.as_tensor(have, device=d),
            torch.as_tensor(tr.obs, device=d),
            torch.as_tensor(tr.action, device=d),
            torch.as_tensor(tr.next_obs, device=d),
            torch.as_tensor(mask, device=d),
        )
        out[have] = nll.cpu().numpy()
        return out

    def fit(self, batch: MetaBatch, iteration: int) -> dict[str, float]:
        ids = np.asarray(batch.task_ids)
        tr, mask = self._own_rows(ids, self.cfg.model_batch_size, heldout=False)
        d = self.ctx.device
        loss = self.model.train_step(
            torch.as_tensor(ids, device=d),
            torch.as_tensor(tr.obs, device=d),
            torch.as_tensor(tr.action, device=d),
            torch.as_tensor(tr.next_obs, device=d),
            torch.as_tensor(mask, device=d),
        )
        return {"relabel/model_nll": loss}

    # ------------------------------------------------------------------ the target

    def _bootstrap(
        self, slots: np.ndarray, traj: np.ndarray, task_ids: np.ndarray, context: Transitions
    ) -> tuple[np.ndarray | None, dict[str, float]]:
        with torch.no_grad():
            agent = self.ctx.agent
            vf, qf = getattr(agent, "target_vf", None), getattr(agent, "qf", None)
            if agent is None or vf is None or qf is None:
                raise TypeError(f"{self.name} needs an agent with a target V-net and a twin Q (PEARL's target_vf, qf)")
            cfg, dev, sel = self.cfg, self.ctx.device, self.selection
            assert sel is not None
            b = sel.batch

            def t(x: np.ndarray) -> torch.Tensor:
                return torch.as_tensor(np.ascontiguousarray(x, dtype=np.float32), device=dev)

            recv = np.unique(slots)
            z_slot = torch.zeros(len(task_ids), agent.latent_dim, device=dev)
            c = Transitions(**{k: getattr(context, k)[recv] for k in _SEL_FIELDS})
            z_slot[torch.as_tensor(recv, device=dev)] = agent.infer(c.to_torch(dev)).sample(self.ctx.torch_rng)
            p, length = traj.size, b.reward.shape[1]
            z = z_slot[torch.as_tensor(slots, device=dev)][:, None, :].expand(p, length, -1)
            obs, act, nxt, pre = t(b.obs[traj]), t(b.action[traj]), t(b.next_obs[traj]), t(b.pre_tanh[traj])
            valid = torch.as_tensor(sel.valid[traj], device=dev)
            done = t(b.terminated[traj])
            reward = self.reward_scale * t(b.reward[traj])
            # policy ratio, log space
            logp = agent.log_prob(obs, z, pre)
            if cfg.behaviour == "stored":
                mu = t(b.log_prob[traj])
            else:
                src = sel.source[traj]
                sctx = self.ctx.encoder.sample_context(src, self.ctx.context_size, self.rng, self.ctx.context_reward)
                z_src = agent.infer(sctx.to_torch(dev)).sample(self.ctx.torch_rng)
                mu = agent.log_prob(obs, z_src[:, None, :].expand(p, length, -1), pre)
            lr_pi, lo_pi, hi_pi = policy_log_ratio(logp, mu, cfg.log_ratio_min, cfg.log_ratio_max)
            rho_pi_full = lr_pi.exp()  # the ratio (numerically clamped): the diagnostic of the paper's Fig. 4
            cut = math.inf if cfg.rho_pi_max is None else cfg.rho_pi_max
            rho_pi = rho_pi_full.clamp_max(cut)  # the weight the target uses
            # dynamics ratio under the target task's model head, floored
            heads = torch.as_tensor(task_ids[slots], device=dev)
            pred = self.model.net.predict(heads, obs, act)
            log_p_src = None
            if cfg.dynamics_ratio == "heads":
                src_heads = torch.as_tensor(sel.source[traj], device=dev)
                log_p_src = self.model.net.predict(src_heads, obs, act).log_prob(nxt)
            lr_d_raw = dynamics_log_ratio(
                pred.log_prob(nxt), pred.log_std, nxt, cfg.sigma, cfg.ratio_per_dim, log_p_source=log_p_src
            )
            lr_d = lr_d_raw.clamp(cfg.log_ratio_min, cfg.log_ratio_max)
            rho_d_model = lr_d.exp()
            rho_d = rho_d_model.clamp_min(self.floor)
            cap = math.inf if cfg.rho_d_max is None else cfg.rho_d_max
            rho_d = rho_d.clamp_max(cap)
            # target networks under z_j
            flat_z = z.reshape(p * length, -1)
            v_s = vf(torch.cat([obs.reshape(p * length, -1), flat_z], -1)).reshape(p, length)
            v_next = vf(torch.cat([nxt.reshape(p * length, -1), flat_z], -1)).reshape(p, length)
            q = qf(torch.cat([obs.reshape(p * length, -1), act.reshape(p * length, -1), flat_z], -1))
            q_sa = q.min(0).values.reshape(p, length)
            last = (valid.sum(1) - 1).clamp_min(0)
            rows = torch.arange(p, device=dev)
            tail = v_next[rows, last]
            out = backward_targets(
                self.target_kind, v_s, q_sa, tail, reward, rho_pi, rho_d, done, valid, self.gamma
            )  # [P, L + 1]
            # diagnostics and the floor's statistics
            rv = rho_var(rho_pi, v_s, v_next, out[:, 1:], self.gamma)
            total, count = floor_statistics(rv, out[:, 1:], valid, done)
            self.var_sum += total
            self.var_count += count
            n_valid = valid.float().sum().clamp_min(1.0)
            mc = sel.mc[sel.target[traj]]
            keep = np.isfinite(mc)
            info = {
                "relabel/rho_pi_mean": float(rho_pi_full[valid].mean()),
                "relabel/rho_pi_truncated": float((rho_pi_full > cut)[valid].float().mean()),
                "relabel/rho_pi_clip_low": float((lo_pi & valid).sum() / n_valid),
                "relabel/rho_pi_clip_high": float((hi_pi & valid).sum() / n_valid),
                "relabel/rho_d_mean": float(rho_d[valid].mean()),
                "relabel/rho_d_floored": float(((rho_d_model < self.floor) & valid).sum() / n_valid),
                "relabel/rho_d_capped": float(((rho_d_model.clamp_min(self.floor) > cap) & valid).sum() / n_valid),
                "relabel/rho_d_clip": float(
                    ((lr_d_raw < cfg.log_ratio_min) | (lr_d_raw > cfg.log_ratio_max))[valid].float().mean()
                ),
                "relabel/rho_d_floor": self.floor,
            }
            if keep.any():
                k = torch.as_tensor(keep, device=dev)
                ref = float(mc[keep].mean())
                info["relabel/value_error_dr"] = abs(float(out[k, 0].mean()) - ref)
                info["relabel/value_error_v"] = abs(float(v_s[k, 0].mean()) - ref)
            return out.cpu().numpy(), info

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "model": self.model.state_dict(),
            "floor": self.floor,
            "var_sum": self.var_sum,
            "var_count": self.var_count,
            "heldout_nll": self.heldout_nll.copy(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.model.load_state_dict(state["model"])
        self.floor = float(state["floor"])
        self.var_sum, self.var_count = float(state["var_sum"]), int(state["var_count"])
        self.heldout_nll = np.asarray(state["heldout_nll"], dtype=np.float64).copy()


class ImportanceSampledTransfer(DoublyRobustTransfer):
    """IST: DRaT's pipeline with a plain per-step importance-sampling target instead of the DR estimate."""

    name = "ist"
    target_kind = "is"


@dataclass(frozen=True)
class TruncatedDRaTConfig(DRaTConfig):
    """DRaT's settings with the policy weight of the target truncated at 1 (our variant, docs/drat.md)."""

    rho_pi_max: float | None = 1.0
    """Truncation of the policy weight used in the target (1: Retrace's ``c = min(1, rho)``; None: the paper's)."""


class TruncatedDoublyRobustTransfer(DoublyRobustTransfer):
    """``drat-trunc``: DRaT with ``min(rho_pi, 1)`` in the target, which measured better than the paper's
    untruncated ratio at small budgets (docs/drat.md)."""

    name = "drat-trunc"
    config_class = TruncatedDRaTConfig


class TruncatedImportanceSampledTransfer(ImportanceSampledTransfer):
    """``ist-trunc``: IST with the same truncation as ``drat-trunc``."""

    name = "ist-trunc"
    config_class = TruncatedDRaTConfig
