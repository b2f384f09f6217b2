"""MIER's test-time extrapolation: continued adaptation and cross-task relabeling (paper §4.3, Alg. 2; REFERENCE
Part B §1.5), and the same test-task data budget for any other agent, so methods compare side by side.

For each test task of a trained MIER run, with its own copy of the agent and its own random streams (seeded by
``(seed, task index)``):

1. collect ``adapt_steps`` transitions (whole trajectories, 1-2 episodes) on the test task with ``phi0``;
2. split them ``train_fraction`` / rest into adaptation and validation data; take ``context_steps`` clipped gradient
   steps on ``phi`` only on the adaptation part (the first ``fast_adapt_steps`` at ``fast_adapt_lr``, then at a tenth
   of it);
3. take ``model_steps`` Adam steps on the context model's weights (the reward model in separate mode) with ``phi``
   fixed, on its NLL plus the log-variance bound penalty (0 disables it, as the reference's negated-joints and
   ant-dir OOD configs do);
4. continue training the meta-trained SAC at ``phi`` for ``epochs x sac_steps_per_epoch`` steps of ``sac_repeat``
   updates each. Every ``relabel_interval`` steps, ``rollout_batch_size`` stored states of ``n_cross_tasks`` random
   train tasks are relabelled by the adapted model (:func:`~metarelabel.models.model_relabel.model_relabel`, mode
   ``model`` or ``off_policy``) into a FIFO model buffer; a SAC batch is ``int(real_ratio * batch_size)`` real
   test-task transitions (the reference's rounding down) and the rest synthetic ones. ``relabel = "none"`` is the
   paper's ablation without cross-task relabeling: the policy keeps training on the test task's own collected data
   only;
5. after step 2 (``epoch 0``) and after every epoch, ``eval_episodes`` deterministic episodes at ``phi``.

A run of another agent (PEARL) is evaluated on the same test tasks with the same adaptation budget, not on MIER's
data: its online-adaptation protocol with as many exploration (prior) trajectories of its own as MIER's adaptation
steps make, then one trajectory from the posterior given them (:func:`metarelabel.evaluate.adapt_online`).

``python -m metarelabel.extrapolate RUN_DIR [--key value ...]`` writes ``extrapolation.json`` into the run directory.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import typing
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from metarelabel.agents.mier import MierAgent
from metarelabel.collect import RolloutRng, rollout
from metarelabel.config.overrides import coerce
from metarelabel.config.schema import ConfigError, in_unit_interval, non_negative, positive
from metarelabel.data.replay import TaskReplay
from metarelabel.data.types import Episodes, TorchTransitions
from metarelabel.envs.base import TaskFamily
from metarelabel.models.mier_model import ModelBatch
from metarelabel.models.model_relabel import model_relabel

TORCH_FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh")


@dataclass(frozen=True)
class ExtrapolationConfig:
    """Test-time extrapolation settings (defaults: the reference's ``mier-extrapolate.json``)."""

    adapt_steps: int = 400
    """Test-task transitions collected with phi0 (whole trajectories; num_sample_steps_for_adaptation)."""
    train_fraction: float = 0.8
    """Share of them that the context and the model adapt on (the rest is validation data)."""
    context_steps: int = 10
    """Gradient steps on phi (num_fast_adapt_steps_for_context)."""
    model_steps: int = 100
    """Adam steps on the context model's weights (in separate mode: the reward model's) at fixed phi, on the NLL plus
    the log-variance bound penalty (num_extra_fast_adapt_steps_for_model; 0 = none)."""
    model_lr: float = 1e-3
    """Learning rate of those steps."""
    epochs: int = 10
    """Extrapolation epochs (num_extrapol_epochs); one evaluation after each."""
    sac_steps_per_epoch: int = 1000
    """SAC steps per epoch (num_sac_steps_per_epoch)."""
    sac_repeat: int = 2
    """SAC updates per step (num_sac_repeat_steps_for_extrapol)."""
    relabel: Literal["model", "off_policy", "none"] = "model"
    """``model``: policy actions and model (s', r); ``off_policy``: stored (a, s', done), model r; ``none``: the
    ablation without cross-task relabeling (train on the test task's own data only)."""
    relabel_interval: int = 250
    """Steps between regenerations of the synthetic data."""
    n_cross_tasks: int = 20
    """Train tasks whose stored states are relabelled each time (num_cross_tasks_for_relabelling)."""
    rollout_batch_size: int = 100_000
    """Stored states relabelled each time, split evenly over the drawn train tasks."""
    model_buffer_size: int = 1_000_000
    """Capacity of the FIFO buffer of synthetic transitions."""
    batch_size: int = 256
    """SAC batch size."""
    real_ratio: float = 0.05
    """Share of a SAC batch drawn from the real test-task transitions (model_real_ratio): ``int(real_ratio *
    batch_size)`` rows (12 of 256), the rest synthetic."""
    eval_episodes: int = 1
    """Deterministic evaluation episodes after each epoch."""
    sample_model: bool = True
    """Relabel with samples of the model's Gaussian (the reference) instead of its mean."""

    def check(self) -> None:
        """Raise :class:`ConfigError` ``"<field>: <what is wrong>"`` for an out-of-range setting."""
        for name in ("adapt_steps", "epochs", "sac_repeat", "relabel_interval", "n_cross_tasks"):
            positive(name, getattr(self, name))
        for name in ("rollout_batch_size", "model_buffer_size", "batch_size", "eval_episodes", "model_lr"):
            positive(name, getattr(self, name))
        for name in ("context_steps", "model_steps", "sac_steps_per_epoch"):
            non_negative(name, getattr(self, name))
        in_unit_interval("real_ratio", self.real_ratio)
        if not 0.0 < self.train_fraction <= 1.0:
            raise ConfigError(f"train_fraction: must be in (0, 1], got {self.train_fraction!r}")
        if self.relabel not in ("model", "off_policy", "none"):
            raise ConfigError(f"relabel: must be model, off_policy or none, got {self.relabel!r}")


@dataclass(frozen=True)
class ExtrapolationResult:
    """Per test task: ``returns`` ``[n_tasks, epochs + 1]`` (column 0: adapted, before any SAC step) and the model's
    validation NLL at phi0, after the context steps and after the model steps."""

    returns: np.ndarray
    val_nll_phi0: np.ndarray
    val_nll_context: np.ndarray
    val_nll_model: np.ndarray

    def to_json(self) -> dict[str, Any]:
        return {k: np.asarray(v).tolist() for k, v in asdict(self).items()}


class _Fifo:
    """A FIFO ring of flat transitions ``[capacity, ...]`` (torch, on the training device)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.data: dict[str, torch.Tensor] = {}
        self.size = 0
        self.head = 0

    def add(self, t: TorchTransitions) -> None:
        rows = {f: getattr(t, f).reshape(-1, *getattr(t, f).shape[2:]) for f in TORCH_FIELDS}
        n = rows["reward"].shape[0]
        if n > self.capacity:
            rows = {k: v[-self.capacity :] for k, v in rows.items()}
            n = self.capacity
        if not self.data:
            self.data = {k: v.new_zeros((self.capacity, *v.shape[1:])) for k, v in rows.items()}
        idx = (self.head + torch.arange(n, device=rows["reward"].device)) % self.capacity
        for k, v in rows.items():
            self.data[k][idx] = v
        self.head = (self.head + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, n: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
        idx = torch.randint(0, self.size, (n,), generator=gen, device=gen.device)
        return {k: v[idx] for k, v in self.data.items()}


def _flat_valid(eps: Episodes, reward_kind: str, device: torch.device) -> dict[str, torch.Tensor]:
    """The valid steps of collected episodes as flat ``[N, ...]`` tensors."""
    v = eps.valid
    arrays = {
        "obs": eps.obs[v],
        "action": eps.action[v],
        "reward": eps.rewards[reward_kind][v],
        "next_obs": eps.next_obs[v],
        "terminated": eps.terminated[v],
        "truncated": eps.truncated[v],
        "log_prob": eps.log_prob[v],
        "pre_tanh": eps.pre_tanh[v],
    }
    return {k: torch.as_tensor(np.asarray(a, np.float32), device=device) for k, a in arrays.items()}


def _as_batch(rows: dict[str, torch.Tensor]) -> TorchTransitions:
    """Flat rows -> a one-slot ``[1, N, ...]`` batch."""
    return TorchTransitions(**{k: rows[k].unsqueeze(0) for k in TORCH_FIELDS})


def _model_rows(rows: dict[str, torch.Tensor]) -> ModelBatch:
    return ModelBatch(rows["obs"][None], rows["action"][None], rows["reward"][None], rows["next_obs"][None])


def collect_adaptation_data(
    family: TaskFamily, agent: MierAgent | Any, task: np.ndarray, n_steps: int, rng: RolloutRng
) -> list[Episodes]:
    """Whole trajectories of ``task`` with the prior belief (phi0 / PEARL's prior z) until ``n_steps`` transitions."""
    env = family.make_env(1)
    out: list[Episodes] = []
    steps = 0
    while steps < n_steps:
        z = agent.prior(1).sample(rng.torch)
        eps = rollout(env, agent, task[None], z, family.horizon, rng)
        out.append(eps)
        steps += int(eps.valid.sum())
    return out


def evaluate_at(
    family: TaskFamily, agent: Any, task: np.ndarray, phi: torch.Tensor, n: int, kind: str, rng: RolloutRng
) -> float:
    """Mean return of ``n`` deterministic episodes of ``task`` with latent ``phi`` ``[1, C]``."""
    env = family.make_env(n)
    eps = rollout(env, agent, np.repeat(task[None], n, 0), phi.expand(n, -1), family.horizon, rng, deterministic=True)
    return float((eps.rewards[kind] * eps.valid).sum(1).mean())


def extrapolate_task(
    agent: MierAgent,
    family: TaskFamily,
    task: np.ndarray,
    train_tasks: np.ndarray,
    rl_buffer: TaskReplay,
    cfg: ExtrapolationConfig,
    rewards: tuple[str, str, str],
    rng: RolloutRng,
    sample_rng: np.random.Generator,
) -> tuple[list[float], tuple[float, float, float]]:
    """Algorithm 2 on one test task with a copy of ``agent`` (the caller's agent is not changed).

    Args:
        rewards: ``(rl, context, eval)`` reward kinds.
        rng: acting RNGs (env initial states; latents, actions, model and batch samples).
        sample_rng: numpy stream of the train-task and stored-state draws.

    Returns:
        ``(returns per epoch, starting with epoch 0; validation NLL at phi0, after the context and model steps)``.
    """
    rl_kind, ctx_kind, eval_kind = rewards
    agent = copy.deepcopy(agent)
    device, gen = agent.device, rng.torch
    acfg = agent.cfg
    # 1. test-task data with phi0 (its context reward for adaptation, its RL reward for the real SAC rows)
    eps = collect_adaptation_data(family, agent, task, cfg.adapt_steps, rng)
    ctx_rows = [_flat_valid(e, ctx_kind, device) for e in eps]
    ctx = {k: torch.cat([r[k] for r in ctx_rows]) for k in TORCH_FIELDS}
    real_rows = [_flat_valid(e, rl_kind, device) for e in eps]
    real = {k: torch.cat([r[k] for r in real_rows]) for k in TORCH_FIELDS}
    # 2. 80/20 split, continued adaptation of phi
    n = ctx["reward"].shape[0]
    perm = torch.randperm(n, generator=gen, device=device)
    n_fit = max(1, int(round(cfg.train_fraction * n)))
    fit = {k: v[perm[:n_fit]] for k, v in ctx.items()}
    val = {k: v[perm[n_fit:]] for k, v in ctx.items()} if n_fit < n else fit
    model = agent.model
    lrs = [
        acfg.fast_adapt_lr if i < acfg.fast_adapt_steps else 0.1 * acfg.fast_adapt_lr for i in range(cfg.context_steps)
    ]
    with torch.no_grad():
        phi0 = model.initial_context(1)
        nll0 = float(model.nll(_model_rows(val), phi0)[0])
    phi = model.adapt(_model_rows(fit), lrs, acfg.inner_grad_clip)
    with torch.no_grad():
        nll_ctx = float(model.nll(_model_rows(val), phi)[0])
    # 3. model fine-tuning at fixed phi, as the reference: the context model only (in separate mode the state model,
    # the same for every task, stays as meta-trained), on its full loss (the NLL and the log-variance bound penalty)
    if cfg.model_steps:
        cm = model.context_model
        optim = torch.optim.Adam([p for n_, p in cm.named_parameters() if n_ != "phi0"], lr=cfg.model_lr)
        for _ in range(cfg.model_steps):
            loss = cm.nll(_model_rows(fit), phi).mean() + cm.bound_penalty(acfg.logvar_bound_weight)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
    with torch.no_grad():
        nll_model = float(model.nll(_model_rows(val), phi)[0])
    # 4. continued SAC training on real + relabelled data
    returns = [evaluate_at(family, agent, task, phi, cfg.eval_episodes, eval_kind, rng)]
    synthetic = _Fifo(cfg.model_buffer_size)
    # real rows per SAC batch: all of it without relabeling; otherwise the reference's int(real_ratio * batch_size)
    n_real = cfg.batch_size if cfg.relabel == "none" else int(cfg.real_ratio * cfg.batch_size)
    n_real_rows = real["reward"].shape[0]
    n_cross = cfg.n_cross_tasks
    per_task = max(1, cfg.rollout_batch_size // n_cross)
    step = 0
    for _ in range(cfg.epochs):
        for _ in range(cfg.sac_steps_per_epoch):
            if cfg.relabel != "none" and step % cfg.relabel_interval == 0:
                ids = sample_rng.choice(train_tasks.shape[0], size=n_cross, replace=n_cross > train_tasks.shape[0])
                stored = rl_buffer.sample(ids, per_task, sample_rng, rl_kind).to_torch(device)
                relabelled = model_relabel(
                    model,
                    phi.expand(n_cross, -1),
                    stored,
                    task,
                    cfg.relabel,
                    lambda o, z: agent.act(o, z, generator=gen),
                    family.terminated,
                    gen,
                    cfg.sample_model,
                )
                synthetic.add(relabelled)
            for _ in range(cfg.sac_repeat):
                idx = torch.randint(0, n_real_rows, (n_real,), generator=gen, device=device)
                rows = {k: v[idx] for k, v in real.items()}
                if n_real < cfg.batch_size:
                    syn = synthetic.sample(cfg.batch_size - n_real, gen)
                    rows = {k: torch.cat([rows[k], syn[k]]) for k in TORCH_FIELDS}
                agent.sac_update(_as_batch(rows), phi, gen)
            step += 1
        returns.append(evaluate_at(family, agent, task, phi, cfg.eval_episodes, eval_kind, rng))
    return returns, (nll0, nll_ctx, nll_model)


def task_rngs(seed: int, task_index: int, device: torch.device) -> tuple[RolloutRng, np.random.Generator]:
    """The streams of test task ``task_index``: ``(acting RNGs, the stored-state sampler)``, all derived from
    ``np.random.SeedSequence([seed, task_index])``, so a task's draws do not depend on what earlier tasks drew."""
    env_ss, torch_ss, sample_ss = np.random.SeedSequence([seed, task_index]).spawn(3)
    gen = torch.Generator(device=device)
    gen.manual_seed(int(torch_ss.generate_state(1, np.uint64)[0]))
    return RolloutRng(np.random.default_rng(env_ss), gen), np.random.default_rng(sample_ss)


def extrapolate(
    agent: MierAgent,
    family: TaskFamily,
    test_tasks: np.ndarray,
    train_tasks: np.ndarray,
    rl_buffer: TaskReplay,
    cfg: ExtrapolationConfig,
    rewards: tuple[str, str, str] = ("dense", "dense", "dense"),
    seed: int = 0,
) -> ExtrapolationResult:
    """:func:`extrapolate_task` on every test task (each from the same meta-trained agent; tasks are independent
    experiments with their own SAC weights, so they run one after the other). Each task draws from its own streams,
    seeded by ``(seed, task index)`` (:func:`task_rngs`), so every ``relabel`` mode starts its SAC training on a task
    from the same adaptation data, context and fine-tuned model."""
    cfg.check()
    rets, nlls = [], []
    for i, task in enumerate(test_tasks):
        rng, sample_rng = task_rngs(seed, i, agent.device)
        r, v = extrapolate_task(agent, family, task, train_tasks, rl_buffer, cfg, rewards, rng, sample_rng)
        rets.append(r)
        nlls.append(v)
    nll = np.asarray(nlls)
    return ExtrapolationResult(np.asarray(rets), nll[:, 0], nll[:, 1], nll[:, 2])


def baseline_same_data(run: Any, cfg: ExtrapolationConfig, seed: int = 0) -> np.ndarray:
    """``[n_test]`` return of a non-MIER run (PEARL) on its test tasks after adapting on the same test-task budget:
    ``ceil(adapt_steps / horizon)`` prior trajectories, then one from the posterior given them (deterministic)."""
    h = run.family.horizon
    k = math.ceil(cfg.adapt_steps / h)
    res = run.evaluate(num_evals=cfg.eval_episodes, seed=seed, num_steps_per_eval=(k + 1) * h, num_exp_traj_eval=k)
    return np.asarray(res["test"].last_return.mean(axis=1))


def main(argv: list[str] | None = None) -> int:
    """``python -m metarelabel.extrapolate RUN_DIR [--<setting> VALUE ...] [--seed N] [--out FILE]``."""
    parser = argparse.ArgumentParser(prog="python -m metarelabel.extrapolate", description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="default RUN_DIR/extrapolation[_<relabel>].json")
    parser.add_argument("--n-test-tasks", type=int, default=None, help="only the first N test tasks")
    for f in fields(ExtrapolationConfig):
        parser.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, default=None)
    args = parser.parse_args(argv)
    try:
        cfg = _parse_cfg({f.name: getattr(args, f.name) for f in fields(ExtrapolationConfig)})
        cfg.check()
        if not (args.run_dir / "config.json").exists():
            raise ConfigError(f"{args.run_dir} is not a run directory (no config.json)")
    except ConfigError as e:
        print(f"metarelabel: error: {e}", file=sys.stderr)
        return 2
    from metarelabel.api import load_run_state
    from metarelabel.checkpoint import CheckpointError

    try:
        run, state = load_run_state(args.run_dir)
    except (ConfigError, CheckpointError) as e:
        print(f"metarelabel: error: {e}", file=sys.stderr)
        return 2
    torch.set_num_threads(run.config.num_threads)  # as training: more threads than free cores is many times slower
    split = run.split
    test = split.test if args.n_test_tasks is None else split.test[: args.n_test_tasks]
    rewards = (run.config.reward.rl, run.config.reward.context, run.config.reward.eval)
    if isinstance(run.agent, MierAgent):
        c = run.config.collect
        buf = TaskReplay(split.train.shape[0], c.replay_buffer_size, run.family.obs_dim, run.family.action_dim,
                         run.family.reward_kinds)  # fmt: skip
        buf.load_state_dict(state["rl_buffer"])
        run.agent.load_full_state(state["agent"])  # the optimizers' moments too: SAC training continues
        res = extrapolate(run.agent, run.family, test, split.train, buf, cfg, rewards, args.seed)
        out: dict[str, Any] = {"method": f"mier/{cfg.relabel}", "settings": asdict(cfg), **res.to_json()}
        name = f"extrapolation_{cfg.relabel}.json"
    else:
        base = baseline_same_data(replace(run, split=replace(split, test=test)), cfg, args.seed)
        out = {"method": run.config.algo, "settings": asdict(cfg), "returns": base[:, None].tolist()}
        name = "extrapolation_baseline.json"
    path = args.out or args.run_dir / name
    path.write_text(json.dumps(out, indent=1))
    r = np.asarray(out["returns"], dtype=float)
    print(f"{out['method']}: mean test return by epoch {np.round(r.mean(0), 2).tolist()} -> {path}")
    return 0


def _parse_cfg(raw: dict[str, str | None]) -> ExtrapolationConfig:
    """The command line's settings (None = not given) read as the config's field types, as ``key=value`` overrides
    are."""
    hints = typing.get_type_hints(ExtrapolationConfig)
    return ExtrapolationConfig(**{k: coerce(k, v, hints[k]) for k, v in raw.items() if v is not None})


if __name__ == "__main__":
    raise SystemExit(main())
