"""Meta-training, top to bottom: collect -> store -> sample -> update -> evaluate -> log -> checkpoint.

:func:`train` is the one entry point; the CLI is a thin layer over it. The algorithm (``algorithms.py``) supplies the
agent (``agents/base.py``) and the relabel/transfer strategy (``relabel/base.py``); this loop is the same for every
method. The schedule is the reference's (oyster ``rl_algorithm.py::train``); the differences are that all tasks of
a phase are collected together and that the evaluation is batched over tasks and runs (see ``docs/pearl.md``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import torch

from metarelabel.agents.base import Agent, Belief
from metarelabel.algorithms import get_algorithm
from metarelabel.api import optimizer_shapes, read_run_config
from metarelabel.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    check_state,
    read_checkpoint,
    write_checkpoint,
)
from metarelabel.collect import NonFiniteError, NonFiniteRollout, RolloutRng, rollout
from metarelabel.config.schema import ConfigError, RunConfig, to_dict
from metarelabel.config.validate import validate
from metarelabel.data.replay import TaskReplay
from metarelabel.data.types import MetaBatch, TorchMetaBatch
from metarelabel.envs.base import BatchedEnv, TaskFamily, TaskSplit
from metarelabel.envs.registry import make_family
from metarelabel.evaluate import AdaptationResult, evaluate_train_test, summarize
from metarelabel.io import atomic_write_bytes, atomic_write_json
from metarelabel.logger import RunLogger
from metarelabel.provenance import write_run_meta
from metarelabel.relabel.base import Relabeler, RewardFn, StrategyContext
from metarelabel.rundir import (
    EnvironmentFault,
    RunGuard,
    check_progress,
    check_run_dir,
    check_run_files,
    fault_message,
    has_run_files,
    out_of_memory,
    progress_rows,
)
from metarelabel.runlock import RunLock
from metarelabel.utils import RunRngs, resolve_device


def config_hash(cfg: RunConfig) -> str:
    """Stable hash of the resolved config (what a checkpoint was made with)."""
    return hashlib.sha256(json.dumps(to_dict(cfg), sort_keys=True).encode()).hexdigest()[:16]


def default_run_dir(cfg: RunConfig, root: Path = Path("runs")) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return root / cfg.env.family / cfg.algo / f"{stamp}_s{cfg.seed}"


class EnvPool:
    """Batched environments of a family, one per slot count, built on first use."""

    def __init__(self, family: TaskFamily) -> None:
        self.family = family
        self._envs: dict[int, BatchedEnv] = {}

    def get(self, n: int) -> BatchedEnv:
        if n not in self._envs:
            self._envs[n] = self.family.make_env(n)
        return self._envs[n]


@dataclass
class Trainer:
    """The mutable state of a meta-training run. Built by :meth:`Trainer.create`; driven by :func:`train`."""

    cfg: RunConfig
    family: TaskFamily
    split: TaskSplit
    agent: Agent
    rl_buffer: TaskReplay
    enc_buffer: TaskReplay
    rngs: RunRngs
    device: torch.device
    envs: EnvPool
    relabeler: Relabeler
    iteration: int = 0
    """Index of the iteration in progress (== number of completed iterations at an iteration boundary)."""
    phase: str = "collect"
    """Where the current iteration stands: ``collect`` (not started) or ``train`` (collected, training)."""
    train_done: int = 0
    """Gradient steps already taken in the current iteration."""
    env_steps: int = 0
    grad_steps: int = 0
    log_rows: int = 0
    """Rows of ``progress.csv`` that belong to completed iterations."""
    loss_sums: dict[str, torch.Tensor] = field(default_factory=dict)
    """Running sums of this iteration's loss diagnostics (averaged into its row)."""
    diag_sums: dict[str, list[float]] = field(default_factory=dict)
    """Relabeling diagnostics of this iteration: key -> [sum, count] over the steps where the value was defined."""
    iter_times: dict[str, float] = field(default_factory=lambda: {"collect": 0.0, "train": 0.0})
    last_eval: dict[str, float] = field(default_factory=dict)
    collect_hits: list[int] = field(default_factory=lambda: [0, 0])
    """This iteration's collected episodes: [entered their true task's success region, all]."""
    found: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """[n_train] some collected episode of the train task entered its true success region (exploration metric)."""
    last_results: dict[str, AdaptationResult] = field(default_factory=dict)
    """Raw results of the latest evaluation (``eval.json`` of a finished run is written from them)."""
    enc_written: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """[n_train] the task's encoder buffer was written (hence cleared) in the current collection round."""

    @classmethod
    def create(
        cls,
        cfg: RunConfig,
        device: torch.device | None = None,
        validated: bool = False,
        reward_fn: RewardFn | None = None,
    ) -> Trainer:
        """Build the run's family, tasks, agent, buffers and strategy.

        Args:
            cfg: the run config; validated here unless ``validated`` says the caller did (once per run).
            device: default ``cfg.device`` resolved.
            reward_fn: the reward the strategy relabels with (default: the family's pure reward).
        """
        if not validated:
            cfg = validate(cfg)
        algo = get_algorithm(cfg.algo)
        device = device or resolve_device(cfg.device)
        family = make_family(cfg.env.family, **cfg.env.params)
        rngs = RunRngs.from_seed(cfg.seed, device)
        split = family.sample_tasks(rngs.tasks, cfg.env.n_train_tasks, cfg.env.n_test_tasks)
        agent = algo.agent.build(family.obs_dim, family.action_dim, cfg.agent, device, rngs.init)
        n_train = split.train.shape[0]
        c = cfg.collect
        rl = TaskReplay(n_train, c.replay_buffer_size, family.obs_dim, family.action_dim, family.reward_kinds)
        enc = TaskReplay(n_train, c.replay_buffer_size, family.obs_dim, family.action_dim, family.reward_kinds)
        ctx = StrategyContext(
            family=family,
            train_tasks=split.train,
            rl=rl,
            encoder=enc,
            batch_size=c.batch_size,
            context_size=c.embedding_batch_size,
            rl_reward=cfg.reward.rl,
            context_reward=cfg.reward.context,
            reward_fn=reward_fn or family.reward,
            device=device,
            rng=rngs.relabel,
            torch_rng=rngs.relabel_torch,
            agent=agent,
        )
        relabeler = algo.strategy(cfg.relabel, ctx)
        tr = cls(cfg, family, split, agent, rl, enc, rngs, device, EnvPool(family), relabeler)
        tr.found = np.zeros(split.train.shape[0], bool)
        tr.enc_written = np.zeros(split.train.shape[0], bool)
        return tr

    @property
    def act_rng(self) -> RolloutRng:
        return RolloutRng(self.rngs.collect_env, self.rngs.act)

    # ------------------------------------------------------------------ collection

    def collect(
        self, task_ids: np.ndarray, n_steps: int, use_posterior: bool, add_to_enc: bool, phase: str = "prior"
    ) -> None:
        """oyster ``collect_data`` for several tasks at once.

        Collects whole trajectories of each task until it has at least ``n_steps`` new transitions (oyster's
        sampler: on a family whose episodes end early, more trajectories than ``ceil(n_steps / horizon)``). The
        tasks that still need data play together, one trajectory per task per round. z is redrawn before every
        trajectory; the first comes from the prior (or, for an agent with ``adapt_before_posterior_phase``, from the
        posterior when ``use_posterior``); with ``use_posterior`` each later one comes from the posterior inferred
        from a fresh ``embedding_batch_size`` context sample of the task's encoder buffer (or of the strategy's
        :meth:`~Relabeler.collection_context`). The strategy's :meth:`~Relabeler.route` may store the episodes under
        other tasks (collection-time relabeling; ``phase`` names the collect call).
        """
        if n_steps <= 0:
            return
        h = self.family.horizon
        collected = np.zeros(len(task_ids), np.int64)
        players = np.arange(len(task_ids))  # positions in task_ids that play the next trajectory
        adapt_first = use_posterior and self.agent.adapt_before_posterior_phase
        belief = self.infer_from_buffer(task_ids) if adapt_first else self.agent.prior(len(task_ids))
        belief_rows = players
        while players.size:
            z = belief.sample(self.rngs.act)
            if belief_rows.size != players.size:  # some tasks have enough: act with the others' latents
                z = z[torch.as_tensor(np.searchsorted(belief_rows, players), device=z.device)]
            ids = task_ids[players]
            env = self.envs.get(len(ids))
            eps = rollout(
                env, self.agent, self.split.train[ids], z, h, self.act_rng, context_reward=self.cfg.reward.context
            )
            routed = self.relabeler.route(ids, eps, self.iteration, phase)
            rows, stored = (ids, eps) if routed is None else routed
            self.rl_buffer.add(rows, stored)
            if add_to_enc:  # a task's encoder buffer is cleared at its first write of the round (as HFR's code)
                fresh = np.unique(rows[~self.enc_written[rows]])
                if not self.agent.keep_context_history:  # MIER keeps every round's context
                    self.enc_buffer.clear(fresh)
                self.enc_written[fresh] = True
                self.enc_buffer.add(rows, stored)
            self.relabeler.observe(ids, eps)
            self.env_steps += int(eps.valid.sum())
            hit = self.family.episode_success(eps.success, eps.valid)
            self.collect_hits[0] += int(hit.sum())
            self.collect_hits[1] += len(ids)
            self.found[ids[hit]] = True
            collected[players] += eps.lengths
            if use_posterior:
                belief, belief_rows = self.infer_from_buffer(ids), players
            players = players[collected[players] < n_steps]

    @torch.no_grad()
    def infer_from_buffer(self, task_ids: np.ndarray) -> Belief:
        size, kind = self.cfg.collect.embedding_batch_size, self.cfg.reward.context
        ctx = self.relabeler.collection_context(task_ids, size, self.rngs.sample, kind)
        if ctx is None:
            ctx = self.enc_buffer.sample_context(task_ids, size, self.rngs.sample, kind)
        return self.agent.infer(ctx.to_torch(self.device))

    def collect_iteration(self) -> None:
        c = self.cfg.collect
        n_train = self.split.train.shape[0]
        self.collect_hits = [0, 0]
        if self.iteration == 0 and c.num_initial_steps > 0:
            everyone = np.arange(n_train)
            self.collect(everyone, c.num_initial_steps, use_posterior=False, add_to_enc=True, phase="initial")
        # Deviation: tasks of one iteration are drawn without replacement (collected in parallel; see docs)
        ids = np.sort(self.rngs.sample.choice(n_train, size=c.num_tasks_sample, replace=False))
        # PEARL clears the encoder buffers of the tasks it collects; clearing each at its first write of the round
        # is the same for every strategy that stores what it collects, and keeps the last data of a task whose
        # paths a collection-time strategy stored under other tasks
        self.enc_written = np.zeros(n_train, bool)
        self.collect(ids, c.num_steps_prior, use_posterior=False, add_to_enc=True)
        self.collect(ids, c.num_steps_posterior, use_posterior=True, add_to_enc=True, phase="posterior")
        self.collect(ids, c.num_extra_rl_steps_posterior, use_posterior=True, add_to_enc=False, phase="extra")

    def collect_metrics(self) -> dict[str, float]:
        """Exploration during meta-training: ``collect/success_episodes`` (share of this iteration's collected
        episodes that entered their true task's success region; the initial pool included) and
        ``collect/train_tasks_found`` (share of train tasks for which any episode so far did)."""
        hits, n = self.collect_hits
        return {
            "collect/success_episodes": hits / n if n else float("nan"),
            "collect/train_tasks_found": float(self.found.mean()) if self.found.size else 0.0,
        }

    # ------------------------------------------------------------------ training

    def train_step(self) -> None:
        """One gradient step on a fresh meta-batch; its diagnostics are added to :attr:`loss_sums`."""
        batch, diag, torch_batch = self.sample_step()
        self.record_step(batch, diag, self.agent.update(torch_batch, self.rngs.train))

    def sample_step(self) -> tuple[MetaBatch, dict[str, float], TorchMetaBatch]:
        """The first half of :meth:`train_step`: the strategy's meta-batch (numpy and on the device) and its
        diagnostics. The seed-batched loop samples every run's, then takes one vectorised step."""
        c = self.cfg.collect
        ids = self.rngs.sample.integers(0, self.split.train.shape[0], size=c.meta_batch)
        batch, diag = self.relabeler.sample(ids, self.rngs.sample, self.iteration)
        return batch, diag, batch.to_torch(self.device)

    def record_step(self, batch: MetaBatch, diag: dict[str, float], info: dict[str, torch.Tensor]) -> None:
        """The second half of :meth:`train_step`: the strategy's :meth:`~Relabeler.fit` and the step's
        diagnostics, once the agent has stepped on ``batch`` (``info`` is what its update returned)."""
        for k, v in info.items():
            self.loss_sums[k] = self.loss_sums[k] + v if k in self.loss_sums else v.clone()
        diag = {**diag, **self.relabeler.fit(batch, self.iteration)}
        for k, x in diag.items():
            acc = self.diag_sums.setdefault(k, [0.0, 0])
            if math.isfinite(x):
                acc[0] += x
                acc[1] += 1
        self.grad_steps += 1
        self.train_done += 1

    def train_steps(self, n: int) -> dict[str, float]:
        """``n`` gradient steps; returns the mean diagnostics of those steps."""
        self.loss_sums, self.diag_sums = {}, {}
        for _ in range(n):
            self.train_step()
        return self.loss_means(n)

    def loss_means(self, n: int) -> dict[str, float]:
        """Per-step means of this iteration's loss and relabeling diagnostics."""
        out = {k: float(v) / max(n, 1) for k, v in self.loss_sums.items()}
        out.update({k: s / c if c else float("nan") for k, (s, c) in self.diag_sums.items()})
        return out

    def non_finite(self) -> str | None:
        """Name of the first non-finite loss diagnostic or parameter tensor, else None."""
        for k, v in self.loss_sums.items():
            if not torch.isfinite(v).all():
                return f"loss {k}"
        for name, p in self.agent.named_parameters():
            if not torch.isfinite(p).all():
                return f"parameter {name}"
        return None

    # ------------------------------------------------------------------ evaluation

    def evaluate(self) -> tuple[dict[str, float], dict[str, AdaptationResult]]:
        results = evaluate_train_test(
            self.family,
            self.envs.get,
            self.agent,
            self.split,
            self.cfg.eval,
            self.cfg.reward.context,
            self.cfg.reward.eval,
            RolloutRng(self.rngs.eval, self.rngs.eval_torch),
            train_data=self.relabeler.adaptation_data(),
        )
        return summarize(results), results

    # ------------------------------------------------------------------ checkpoints

    def state(self, include_buffers: bool = True) -> dict[str, Any]:
        """Everything needed to continue the run exactly (see ``docs/reliability.md``)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "config_hash": config_hash(self.cfg),
            "config": to_dict(self.cfg),
            "iteration": self.iteration,
            "phase": self.phase,
            "train_done": self.train_done,
            "env_steps": self.env_steps,
            "grad_steps": self.grad_steps,
            "log_rows": self.log_rows,
            "loss_sums": dict(self.loss_sums),
            "diag_sums": {k: list(v) for k, v in self.diag_sums.items()},
            "relabeler": self.relabeler.state_dict(),
            "iter_times": dict(self.iter_times),
            "last_eval": dict(self.last_eval),
            "last_results": {k: dataclasses.asdict(v) for k, v in self.last_results.items()},
            "collect_hits": list(self.collect_hits),
            "found": self.found.copy(),
            "agent": self.agent.full_state(),
            "rngs": self.rngs.state(),
            "split": {"train": self.split.train, "test": self.split.test},
            "rl_buffer": self.rl_buffer.state_dict() if include_buffers else None,
            "enc_buffer": self.enc_buffer.state_dict() if include_buffers else None,
        }

    def restore(self, state: dict[str, Any], path: Path | str = "checkpoint") -> None:
        """Load a :meth:`state` (of the same config) into this freshly created trainer.

        The state is checked against this trainer's own (:func:`~metarelabel.checkpoint.check_state`: keys, types,
        shapes, counter ranges) before anything is restored.

        Raises:
            CheckpointError: one line naming ``path`` and what does not fit.
        """
        c = self.cfg.collect
        check_state(
            state, self.state(), path, c.num_iterations, c.num_train_steps_per_itr, optimizer_shapes(self.agent)
        )
        if state["rl_buffer"] is None:
            raise CheckpointError(
                f"checkpoint {path} has no replay buffers (checkpoint_buffers=false); it cannot be resumed exactly"
            )
        try:
            self._restore(state)
        except (KeyError, TypeError, ValueError, IndexError, AttributeError, RuntimeError) as e:
            if out_of_memory(e):
                raise
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            what = f"{type(e).__name__}: {first}"
            raise CheckpointError(f"checkpoint {path} does not fit its run ({what}); refused") from e

    def _restore(self, state: dict[str, Any]) -> None:
        for k in ("iteration", "phase", "train_done", "env_steps", "grad_steps", "log_rows"):
            setattr(self, k, state[k])
        self.loss_sums = dict(state["loss_sums"])
        self.diag_sums = {k: list(v) for k, v in state["diag_sums"].items()}
        self.relabeler.load_state_dict(state["relabeler"])
        self.iter_times = dict(state["iter_times"])
        self.last_eval = dict(state["last_eval"])
        self.last_results = {k: AdaptationResult(**v) for k, v in state["last_results"].items()}
        self.collect_hits = list(state["collect_hits"])
        self.found = np.asarray(state["found"], dtype=bool).copy()
        self.agent.load_full_state(state["agent"])
        self.rngs.load_state(state["rngs"])
        self.split = TaskSplit(np.asarray(state["split"]["train"]), np.asarray(state["split"]["test"]))
        self.rl_buffer.load_state_dict(state["rl_buffer"])
        self.enc_buffer.load_state_dict(state["enc_buffer"])


class TrainingInterrupted(RuntimeError):
    """SIGINT or SIGTERM arrived; a checkpoint was written and the run can be resumed."""

    def __init__(self, signum: int, run_dir: Path | Sequence[Path]) -> None:
        self.signum = signum
        dirs = [run_dir] if isinstance(run_dir, Path) else list(run_dir)
        written = "checkpoint written" if len(dirs) == 1 else f"checkpoints of {len(dirs)} runs written"
        super().__init__(
            f"interrupted by {signal.Signals(signum).name}; {written}; "
            f"resume with: metarelabel train --resume {' '.join(str(d) for d in dirs)}"
        )


def load_checkpoint(path: Path, cfg: RunConfig) -> dict[str, Any]:
    """Read and check a checkpoint: a regular file in its run directory, intact (checksum), safe to load, current
    format, made with ``cfg`` (its structure is checked by :meth:`Trainer.restore`). Raises CheckpointError."""
    state = read_checkpoint(path, within=path.parent.parent)
    if state.get("config_hash") != config_hash(cfg):
        raise CheckpointError(f"checkpoint {path} was made with another config than {path.parent.parent}/config.json")
    return state


class _StopRequest:
    """SIGINT/SIGTERM set a flag; the loop checkpoints and stops at its next safe point (within one step)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.signum = signum

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


RUN_ARTIFACTS = (
    "config.json",
    "meta.json",
    "tasks.npz",
    "progress.csv",
    "eval.json",
    "learning_curve.png",
    "tb",
    "checkpoints",
)


def _remove_run_artifacts(run_dir: Path) -> None:
    """Delete what a previous run wrote into ``run_dir`` (and nothing else), for ``overwrite``."""
    import shutil

    for name in RUN_ARTIFACTS:
        p = run_dir / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def _eval_keys_nan(row: dict[str, float]) -> dict[str, float]:
    return {k: float("nan") for k in row}


def format_eval_table(results: dict[str, AdaptationResult]) -> str:
    """A small text table of the final evaluation (the terminal output of ``train`` and ``eval``)."""
    lines = [
        f"{'tasks':<6} {'n':>3} {'return ep1':>11} {'return last':>12} {'success last':>13} {'success any':>12}",
    ]
    for name, res in results.items():
        lines.append(
            f"{name:<6} {res.returns.shape[0]:>3} {res.curve[0]:>11.3f} {res.last_return.mean():>12.3f} "
            f"{res.last_success.mean():>13.1%} {res.any_success.mean():>12.1%}"
        )
    return "\n".join(lines)


def eval_json(results: dict[str, AdaptationResult], row: dict[str, float], cfg: RunConfig) -> dict[str, Any]:
    return {
        "protocol": {
            "num_evals": cfg.eval.num_evals,
            "num_steps_per_eval": cfg.eval.num_steps_per_eval,
            "num_exp_traj_eval": cfg.eval.num_exp_traj_eval,
            "deterministic": cfg.eval.deterministic,
            "context_reward": cfg.reward.context,
            "eval_reward": cfg.reward.eval,
        },
        "summary": row,
        "returns": {k: v.to_json()["returns"] for k, v in results.items()},
        "success": {k: v.to_json()["success"] for k, v in results.items()},
    }


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` returns: the run directory and the final evaluation."""

    run_dir: Path
    final_eval: dict[str, float]
    results: dict[str, AdaptationResult]


def train(
    cfg: RunConfig | None = None,
    run_dir: Path | str | None = None,
    overwrite: bool = False,
    resume: bool = False,
    on_iteration: Callable[[int, dict[str, float]], None] | None = None,
    quiet: bool = False,
) -> TrainResult:
    """Meta-train ``cfg`` into ``run_dir`` and evaluate; see the module docstring.

    Args:
        cfg: the run's config (validated before any work starts). With ``resume`` it must be None or equal to
            the run's ``config.json``.
        run_dir: output directory; default ``runs/<family>/<algo>/<timestamp>_s<seed>``. Must not exist unless
            ``overwrite`` or ``resume``.
        overwrite: replace an existing run directory's contents.
        resume: continue the run in ``run_dir`` from its last checkpoint, exactly (``docs/reliability.md``).
        on_iteration: called with ``(iteration, row)`` after each logged row.
        quiet: no progress bar and no final table.

    Raises:
        ConfigError, CheckpointError, FileExistsError: bad input, before any work starts (RunDirBusy, a
            ConfigError: another process owns ``run_dir``).
        TrainingInterrupted: SIGINT/SIGTERM arrived; a checkpoint was written first.
        NonFiniteError: a loss or parameter became NaN/inf; a diagnostic checkpoint was written.
        EnvironmentFault: a write failed (full disk, read-only directory) or memory ran out; the last checkpoint
            written stays intact.
    """
    guard = RunGuard()
    with _faults([guard]):
        return _train(cfg, run_dir, overwrite, resume, on_iteration, quiet, guard)


@contextlib.contextmanager
def _faults(guards: Sequence[RunGuard]) -> Iterator[None]:
    """Environment failures become one-line :class:`EnvironmentFault` s naming the (first) run; the run locks are
    released."""
    guard = guards[0]
    try:
        yield
    except (FileExistsError, FileNotFoundError) as e:
        if e.filename is None:  # raised by this module: bad input
            raise
        raise EnvironmentFault(fault_message(e, guard)) from e
    except OSError as e:
        raise EnvironmentFault(fault_message(e, guard)) from e
    except MemoryError as e:
        raise EnvironmentFault(fault_message(e, guard)) from e
    except RuntimeError as e:
        if out_of_memory(e):
            raise EnvironmentFault(fault_message(e, guard)) from e
        raise
    finally:
        for g in guards:
            if g.lock is not None:
                g.lock.release()


def _prepare(
    cfg: RunConfig | None, run_dir: Path | str | None, overwrite: bool, resume: bool, guard: RunGuard
) -> tuple[RunConfig, Path, Trainer | None]:
    """Check a run's input before any work: its config, run directory and (to resume) checkpoint, restored into
    the trainer returned (None: a fresh start, or a resume of a run that never checkpointed)."""
    trainer = None
    if resume:
        if run_dir is None:
            raise ConfigError("resume needs the run directory")
        run_dir = Path(run_dir)
        cfg_path = run_dir / "config.json"
        if not cfg_path.exists():
            raise ConfigError(f"cannot resume {run_dir}: no config.json (not a run directory)")
        guard.lock = RunLock.acquire(run_dir)
        guard.run_dir = run_dir
        check_run_files(run_dir)  # no FIFO, device or symlink out of the directory is read or written through
        saved = read_run_config(run_dir)
        if cfg is not None and cfg != saved:
            raise ConfigError(f"cannot resume {run_dir} with a different config (drop the overrides)")
        cfg = saved
        ckpt = run_dir / "checkpoints" / "last.pt"
        if ckpt.exists():
            trainer = Trainer.create(cfg, validated=True)
            trainer.restore(load_checkpoint(ckpt, cfg), ckpt)  # checked whole before anything is restored
        elif rows := progress_rows(run_dir):  # a run that logged rows has checkpointed: last.pt was lost
            raise ConfigError(
                f"cannot resume {run_dir}: checkpoints/last.pt is missing but progress.csv has {rows} rows; "
                "restore the checkpoint, or start over in a new --run-dir (or with --overwrite)"
            )
        check_progress(run_dir, trainer.log_rows if trainer is not None else 0)
    else:
        if cfg is None:
            raise ConfigError("train() needs a config")
        cfg = validate(cfg)
        run_dir = check_run_dir(run_dir) if run_dir is not None else default_run_dir(cfg)
        if run_dir.exists() and has_run_files(run_dir) and not overwrite:
            raise _exists(run_dir)
    return cfg, run_dir, trainer


def _exists(run_dir: Path) -> FileExistsError:
    return FileExistsError(f"run directory {run_dir} exists; pass --resume to continue it or --overwrite to replace it")


class _RunLoop:
    """One run's meta-training loop (see the module docstring), in the pieces the seed-batched loop interleaves:
    :meth:`collect`, gradient steps (:meth:`step`, or the batched step's :meth:`Trainer.sample_step` and
    :meth:`Trainer.record_step`), :meth:`end_iteration`, :meth:`finish`."""

    def __init__(
        self,
        cfg: RunConfig,
        run_dir: Path,
        trainer: Trainer | None,
        overwrite: bool,
        resume: bool,
        on_iteration: Callable[[int, dict[str, float]], None] | None,
        quiet: bool,
        guard: RunGuard,
        bar: bool = True,
    ) -> None:
        self.cfg, self.run_dir, self.resume, self.on_iteration, self.quiet = cfg, run_dir, resume, on_iteration, quiet
        tr = self.tr = trainer if trainer is not None else Trainer.create(cfg, validated=True)
        if not resume:
            run_dir.mkdir(parents=True, exist_ok=True)
            guard.lock = RunLock.acquire(run_dir)
            if has_run_files(run_dir) and not overwrite:  # another process started it meanwhile
                raise _exists(run_dir)
            guard.run_dir = run_dir
            if overwrite:
                _remove_run_artifacts(run_dir)
            atomic_write_json(run_dir / "config.json", to_dict(cfg))
            tasks = io.BytesIO()
            np.savez(tasks, train=tr.split.train, test=tr.split.test)
            atomic_write_bytes(run_dir / "tasks.npz", tasks.getvalue())
        choice = getattr(tr.agent, "precision_choice", None)  # agent.precision resolved (auto: agents/precision.py)
        if choice is not None and choice.requested == "auto" and not quiet:
            print(f"agent.precision=auto: {choice.chosen} ({choice.reason})")
        extra = None if choice is None else {"agent_precision": choice.to_dict()}
        write_run_meta(run_dir, resumed=resume, extra=extra)
        guard.run_dir = run_dir
        (run_dir / "checkpoints").mkdir(exist_ok=True)
        self.ckpt_path = run_dir / "checkpoints" / "last.pt"
        self.n_it = cfg.collect.num_iterations
        self.n_steps = cfg.collect.num_train_steps_per_itr
        self.bar = None
        if bar and cfg.progress_bar and not quiet:
            from tqdm import tqdm

            self.bar = tqdm(total=self.n_it, initial=tr.iteration, desc=f"{cfg.algo} {cfg.env.family}", unit="it")
        self.start = time.perf_counter() - tr.iter_times.get("elapsed", 0.0)
        self.results: dict[str, AdaptationResult] = {}
        self.before_checkpoint: Callable[[], None] | None = None
        """Called before every checkpoint (the seed-batched step writes its optimizer state into the agent)."""

    def open_logger(self, stack: contextlib.ExitStack) -> None:
        wandb_config = to_dict(self.cfg) if self.cfg.wandb else None
        self.logger = stack.enter_context(RunLogger(self.run_dir, self.cfg.tensorboard, self.resume, wandb_config))
        if self.resume:
            self.logger.truncate_after(self.tr.log_rows)  # rows written after the checkpoint are redone

    def checkpoint(self, path: Path | None = None) -> None:
        if self.before_checkpoint is not None:
            self.before_checkpoint()
        self.tr.iter_times["elapsed"] = time.perf_counter() - self.start
        write_checkpoint(self.tr.state(include_buffers=self.cfg.checkpoint_buffers), path or self.ckpt_path)

    @property
    def done(self) -> bool:
        return self.tr.iteration >= self.n_it

    @property
    def steps_left(self) -> int:
        """Gradient steps left in the current iteration."""
        return self.n_steps - self.tr.train_done

    def collect(self) -> None:
        """collect -> store (if this iteration has not collected yet)."""
        tr = self.tr
        if tr.phase == "collect":
            t0 = time.perf_counter()
            try:
                tr.collect_iteration()
            except NonFiniteRollout as e:
                self.stop_non_finite(f"{e.what} in collection")
            tr.iter_times["collect"] = time.perf_counter() - t0
            tr.iter_times["train"] = 0.0
            tr.phase, tr.train_done, tr.loss_sums, tr.diag_sums = "train", 0, {}, {}

    def step(self) -> None:
        """sample -> update: one gradient step."""
        t0 = time.perf_counter()
        self.tr.train_step()
        self.tr.iter_times["train"] += time.perf_counter() - t0

    def stop_non_finite(self, bad: str) -> NoReturn:
        """The NaN guard: write the run's state to ``diagnostic_it<N>.pt`` beside the untouched ``last.pt`` and
        raise NonFiniteError naming ``bad`` (a loss, a parameter, or an action, observation or reward of a
        rollout)."""
        it = self.tr.iteration
        diag = self.run_dir / "checkpoints" / f"diagnostic_it{it}.pt"
        self.checkpoint(diag)
        ckpt = self.ckpt_path
        good = f"last good checkpoint {ckpt}" if ckpt.is_file() else "no checkpoint written before"
        raise NonFiniteError(f"non-finite {bad} at iteration {it}; {good}, diagnostic {diag}")

    def end_iteration(self) -> None:
        """The iteration's non-finite check, evaluation, log row, checkpoint and progress bar."""
        tr, cfg, n_it, it = self.tr, self.cfg, self.n_it, self.tr.iteration
        bad = tr.non_finite()
        if bad is not None:
            self.stop_non_finite(bad)
        # -- evaluate
        t0 = time.perf_counter()
        if it % cfg.eval.every == 0 or it == n_it - 1:
            try:
                eval_row, self.results = tr.evaluate()
            except NonFiniteRollout as e:
                self.stop_non_finite(f"{e.what} in evaluation")
            tr.last_eval, tr.last_results = eval_row, self.results
        else:
            eval_row = _eval_keys_nan(tr.last_eval)
        eval_s = time.perf_counter() - t0
        # -- log
        row: dict[str, float] = {
            "Iteration": it,
            "Number of env steps total": tr.env_steps,
            "Number of train steps total": tr.grad_steps,
            **tr.loss_means(self.n_steps),
            **tr.collect_metrics(),
            **eval_row,
            "time/collect_s": tr.iter_times["collect"],
            "time/train_s": tr.iter_times["train"],
            "time/eval_s": eval_s,
            "time/total_s": time.perf_counter() - self.start,
        }
        self.logger.log(row, step=tr.env_steps)
        tr.log_rows += 1
        if self.on_iteration is not None:
            self.on_iteration(it, row)
        # -- checkpoint
        tr.iteration, tr.phase, tr.train_done, tr.loss_sums, tr.diag_sums = it + 1, "collect", 0, {}, {}
        if tr.iteration % cfg.checkpoint_every == 0 or tr.iteration == n_it:
            self.checkpoint()
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(
                test_return=f"{tr.last_eval.get('AverageReturn_all_test_tasks', float('nan')):.2f}",
                success=f"{tr.last_eval.get('eval_test/success_last', float('nan')):.0%}",
                goals_found=f"{tr.collect_metrics()['collect/train_tasks_found']:.0%}",
            )

    def finish(self) -> TrainResult:
        """eval.json, the learning curve and the final table."""
        tr, cfg, run_dir, results = self.tr, self.cfg, self.run_dir, self.results
        if self.bar is not None:
            self.bar.close()
        if not results:  # resumed a finished run: its stored final evaluation, not a new one
            results = tr.last_results or tr.evaluate()[1]
            print(
                f"{run_dir} was already finished ({self.n_it} iterations): nothing retrained; eval.json rewritten "
                "whole from the final evaluation stored in the checkpoint (same content)"
            )
        atomic_write_json(run_dir / "eval.json", eval_json(results, tr.last_eval, cfg))
        try:
            from metarelabel.experiments.plot import plot_runs

            plot_runs([run_dir], run_dir / "learning_curve.png", title=f"{cfg.algo} on {cfg.env.family}")
        except Exception as e:  # a plot must never cost a finished run
            print(f"warning: learning curve not written: {e}")
        if not self.quiet:
            found = tr.collect_metrics()["collect/train_tasks_found"]
            print(f"\nTrain tasks whose success region a collected episode entered during meta-training: {found:.0%}")
            print(f"Final evaluation ({cfg.reward.eval} return, {run_dir}):")
            print(format_eval_table(results))
        return TrainResult(run_dir, tr.last_eval, results)


def _train(
    cfg: RunConfig | None,
    run_dir: Path | str | None,
    overwrite: bool,
    resume: bool,
    on_iteration: Callable[[int, dict[str, float]], None] | None,
    quiet: bool,
    guard: RunGuard,
) -> TrainResult:
    cfg, run_dir, trainer = _prepare(cfg, run_dir, overwrite, resume, guard)
    torch.set_num_threads(cfg.num_threads)
    loop = _RunLoop(cfg, run_dir, trainer, overwrite, resume, on_iteration, quiet, guard)
    with contextlib.ExitStack() as stack, _StopRequest() as stop:
        loop.open_logger(stack)

        def stop_if_requested() -> None:
            if stop.signum is not None:
                loop.checkpoint()
                raise TrainingInterrupted(stop.signum, run_dir)

        while not loop.done:
            loop.collect()
            while loop.steps_left > 0:  # interruptible between gradient steps
                stop_if_requested()
                loop.step()
            loop.end_iteration()
            stop_if_requested()
    return loop.finish()


# ---------------------------------------------------------------------------- several seeds in one process


def seed_batchable(cfg: RunConfig) -> str | None:
    """Why runs of ``cfg`` cannot share one vectorised gradient step (None: they can; ``agents/seed_batch.py``)."""
    from metarelabel.agents.pearl import PearlAgent

    agent = get_algorithm(cfg.algo).agent
    if agent is not PearlAgent:
        return f"{cfg.algo}'s agent ({agent.__name__}) has no seed-batched step; only PEARL's agent has one"
    return None


def _seedless(cfg: RunConfig) -> dict[str, Any]:
    d = to_dict(cfg)
    d.pop("seed")
    return d


def train_seeds(
    cfgs: Sequence[RunConfig] | None,
    run_dirs: Sequence[Path | str],
    overwrite: bool = False,
    resume: bool = False,
    quiet: bool = False,
    batched: bool = True,
) -> list[TrainResult]:
    """Train (or ``resume``) S runs of one config that differ only in their seed, in one process.

    Where the algorithm allows (:func:`seed_batchable`), every gradient step of the S runs is one vectorised step
    over stacked weights (:class:`~metarelabel.agents.seed_batch.SeedBatchedPearl`); collection, strategy,
    evaluation, logs and checkpoints stay each run's own, so each run directory is complete and resumes alone or
    with the others. Otherwise (or with ``batched=False``, or resumed runs that stopped at different points) the
    runs train one after the other, each exactly as :func:`train` would.

    Args:
        cfgs: one config per run (differing only in ``seed``); None with ``resume``.
        run_dirs: one directory per run.

    Raises:
        As :func:`train`; a ConfigError also when the configs differ in anything but the seed.
    """
    dirs = [Path(d) for d in run_dirs]
    if not dirs:
        raise ConfigError("train_seeds needs at least one run directory")
    if len(set(dirs)) != len(dirs):
        raise ConfigError(f"train_seeds got the same run directory twice: {[str(d) for d in dirs]}")
    if resume:
        if cfgs is not None:
            raise ConfigError("resuming runs takes their run directories only, no configs")
        plain = [None] * len(dirs)
    else:
        if cfgs is None or len(cfgs) != len(dirs):
            raise ConfigError(f"train_seeds needs one config per run directory, got {len(cfgs or [])} for {len(dirs)}")
        plain = list(cfgs)
    guards = [RunGuard() for _ in dirs]
    with _faults(guards):
        prepared = [_prepare(c, d, overwrite, resume, g) for c, d, g in zip(plain, dirs, guards, strict=True)]
        cfg0 = prepared[0][0]
        for c, d, _ in prepared[1:]:
            if _seedless(c) != _seedless(cfg0):
                raise ConfigError(f"{d} and {dirs[0]} differ in more than their seed: train them separately")
        seeds = [c.seed for c, _, _ in prepared]
        if len(set(seeds)) != len(seeds):
            raise ConfigError(f"train_seeds got the seed twice: {seeds}")
        points = {_progress_point(st) for _, _, st in prepared}
        why = seed_batchable(cfg0) if batched else "seed batching was turned off"
        if why is None and len(points) > 1:
            why = f"the runs stopped at different points {sorted(points)}"
        if why is not None or len(dirs) == 1:
            for g in guards:  # each run takes its own lock again in train()
                if g.lock is not None:
                    g.lock.release()
                    g.lock = None
            if why is not None and len(dirs) > 1 and not quiet:
                print(f"training the {len(dirs)} runs one after the other: {why}")
            runs = [(c, d) for c, d, _ in prepared]
            del prepared  # each run is prepared (and its checkpoint restored) again by train()
            return [train(None if resume else c, d, overwrite=overwrite, resume=resume, quiet=quiet) for c, d in runs]
        return _train_batched(prepared, overwrite, resume, quiet, guards)


def _progress_point(tr: Trainer | None) -> tuple[int, str, int]:
    if tr is None:
        return (0, "collect", 0)
    return (tr.iteration, tr.phase, tr.train_done)


def _train_batched(
    prepared: list[tuple[RunConfig, Path, Trainer | None]],
    overwrite: bool,
    resume: bool,
    quiet: bool,
    guards: list[RunGuard],
) -> list[TrainResult]:
    from metarelabel.agents.seed_batch import SeedBatchedPearl

    cfg0 = prepared[0][0]
    torch.set_num_threads(cfg0.num_threads)
    loops = [
        _RunLoop(c, d, st, overwrite, resume, None, quiet, g, bar=False)
        for (c, d, st), g in zip(prepared, guards, strict=True)
    ]
    step = SeedBatchedPearl([lp.tr.agent for lp in loops])  # type: ignore[misc]
    for lp in loops:
        lp.before_checkpoint = step.export_optimizers
    bar = None
    if cfg0.progress_bar and not quiet:
        from tqdm import tqdm

        seeds = ",".join(str(c.seed) for c, _, _ in prepared)
        desc = f"{cfg0.algo} {cfg0.env.family} seeds {seeds}"
        bar = tqdm(total=loops[0].n_it, initial=loops[0].tr.iteration, desc=desc, unit="it")
    with contextlib.ExitStack() as stack, _StopRequest() as stop:
        for lp in loops:
            lp.open_logger(stack)

        def stop_if_requested() -> None:
            if stop.signum is not None:
                for lp in loops:
                    lp.checkpoint()
                raise TrainingInterrupted(stop.signum, [lp.run_dir for lp in loops])

        while not loops[0].done:
            for lp in loops:
                lp.collect()
            while loops[0].steps_left > 0:  # interruptible between gradient steps
                stop_if_requested()
                t0 = time.perf_counter()
                samples = [lp.tr.sample_step() for lp in loops]
                infos = step.update([s[2] for s in samples], [lp.tr.rngs.train for lp in loops])
                for lp, (batch, diag, _), info in zip(loops, samples, infos, strict=True):
                    lp.tr.record_step(batch, diag, info)
                dt = time.perf_counter() - t0  # the shared step's wall time counts for every run
                for lp in loops:
                    lp.tr.iter_times["train"] += dt
            for lp in loops:
                lp.end_iteration()
            if bar is not None:
                bar.update(1)
                last = [lp.tr.last_eval.get("AverageReturn_all_test_tasks", float("nan")) for lp in loops]
                bar.set_postfix(test_return=f"{np.nanmean(last) if not np.isnan(last).all() else float('nan'):.2f}")
            stop_if_requested()
    if bar is not None:
        bar.close()
    return [lp.finish() for lp in loops]
