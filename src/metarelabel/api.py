"""Load a trained run, evaluate it, and adapt it online to a new task one step at a time.

This is the save/load/predict path users of the reference asked for::

    run = load_run("runs/point-robot/pearl/...")
    env = FamilyEnv(run.family, task=np.array([0.0, 1.0]), reward_kind="dense")
    adapter = run.adapter()
    for episode in range(5):
        obs, _ = env.reset(seed=episode)
        done = False
        while not done:
            action = adapter.act(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            adapter.observe(obs, action, reward, next_obs)
            obs, done = next_obs, terminated or truncated
        adapter.end_episode()        # folds the episode into the posterior over the task
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from metarelabel.agents.base import Agent
from metarelabel.algorithms import get_algorithm
from metarelabel.checkpoint import CheckpointError, check_state, read_checkpoint
from metarelabel.collect import NonFiniteError, NonFiniteRollout, RolloutRng
from metarelabel.config.presets import from_dict
from metarelabel.config.schema import ConfigError, EvalConfig, RunConfig
from metarelabel.config.validate import validate
from metarelabel.data.types import TorchTransitions, Transitions
from metarelabel.envs.base import TaskFamily, TaskSplit
from metarelabel.envs.registry import make_family
from metarelabel.evaluate import AdaptationResult, evaluate_train_test
from metarelabel.rundir import NotPlainFile, plain_file_problem, read_plain_file
from metarelabel.utils import resolve_device


@dataclass
class Run:
    """A trained run loaded from its directory."""

    run_dir: Path
    config: RunConfig
    family: TaskFamily
    agent: Agent
    split: TaskSplit

    def adapter(self, deterministic: bool | None = None, seed: int = 0) -> Adapter:
        """An :class:`Adapter` using this run's evaluation protocol (exploration trajectories, context reward)."""
        det = self.config.eval.deterministic if deterministic is None else deterministic
        return Adapter(self.agent, self.config.eval.num_exp_traj_eval, det, seed)

    def eval_config(
        self,
        num_evals: int | None = None,
        n_train_tasks: int | None = None,
        num_steps_per_eval: int | None = None,
        num_exp_traj_eval: int | None = None,
        deterministic: bool | None = None,
    ) -> EvalConfig:
        """The run's evaluation protocol (``config.eval``) with the given fields replaced (None keeps them)."""
        e = self.config.eval
        return replace(
            e,
            num_evals=num_evals or e.num_evals,
            num_steps_per_eval=num_steps_per_eval or e.num_steps_per_eval,
            num_exp_traj_eval=e.num_exp_traj_eval if num_exp_traj_eval is None else num_exp_traj_eval,
            deterministic=e.deterministic if deterministic is None else deterministic,
            n_train_tasks=e.n_train_tasks if n_train_tasks is None else n_train_tasks,
        )

    def evaluate(
        self,
        num_evals: int | None = None,
        seed: int = 0,
        n_train_tasks: int | None = None,
        num_steps_per_eval: int | None = None,
        num_exp_traj_eval: int | None = None,
        deterministic: bool | None = None,
    ) -> dict[str, AdaptationResult]:
        """Re-run the online-adaptation evaluation on the run's test tasks and on train tasks.

        Arguments left None keep the run's protocol (``config.eval``); the others replace it, e.g. to evaluate a
        ``fast`` run under the paper's protocol (``num_steps_per_eval=400, num_exp_traj_eval=5``), or with sampled
        actions (``deterministic=False``).

        Raises:
            NonFiniteError: an action, observation or reward became NaN or infinite (a diverged agent); one line.
        """
        e = self.eval_config(num_evals, n_train_tasks, num_steps_per_eval, num_exp_traj_eval, deterministic)
        rng = np.random.default_rng(seed)
        gen = torch.Generator(device=self.agent.device)
        gen.manual_seed(seed)
        try:
            return evaluate_train_test(
                self.family,
                self.family.make_env,
                self.agent,
                self.split,
                e,
                self.config.reward.context,
                self.config.reward.eval,
                RolloutRng(rng, gen),
            )
        except NonFiniteRollout as err:
            raise NonFiniteError(
                f"non-finite {err.what} in the evaluation of {self.run_dir} (the agent has diverged: "
                f"{self._non_finite_weights() or 'its weights are finite, its outputs are not'})"
            ) from err

    def _non_finite_weights(self) -> str | None:
        for name, p in self.agent.named_parameters():
            if not torch.isfinite(p).all():
                return f"non-finite parameter {name}"
        return None


def read_run_config(run_dir: Path) -> RunConfig:
    """The validated config of the run in ``run_dir``; ConfigError (one line) for a missing or unreadable one."""
    cfg_path = run_dir / "config.json"
    why = plain_file_problem(cfg_path, run_dir)
    if why is not None:
        raise ConfigError(f"{cfg_path} is {why}, not a run config; refused")
    if not cfg_path.is_file():
        raise ConfigError(f"{run_dir} is not a run directory (no config.json)")
    try:
        cfg = from_dict(json.loads(read_plain_file(cfg_path, run_dir).decode("utf-8")))
    except NotPlainFile as e:
        raise ConfigError(f"{cfg_path} is {e}, not a run config; refused") from None
    except ConfigError as e:
        raise ConfigError(f"{cfg_path} is not a valid run config ({e})") from e
    except (ValueError, TypeError, KeyError, AttributeError, RecursionError) as e:  # JSON, encoding, shape
        raise ConfigError(f"{cfg_path} is not a readable run config ({type(e).__name__}: {e})") from e
    except OSError as e:
        raise ConfigError(f"{cfg_path} cannot be read ({e.strerror or e})") from e
    try:
        return validate(cfg)
    except ConfigError as e:
        raise ConfigError(f"{cfg_path} is not a valid run config ({e})") from e


def load_run(run_dir: Path | str, device: str | torch.device = "cpu", checkpoint: str = "last") -> Run:
    """Load a run's config, tasks and trained agent from ``run_dir/checkpoints/<checkpoint>.pt``.

    The checkpoint is verified (checksum) and unpickled with ``weights_only=True``: loading runs no code.

    Raises:
        ConfigError: no run directory, an unreadable or invalid ``config.json`` (e.g. an unregistered family), an
            unavailable device, or no such checkpoint.
        CheckpointError: a damaged, foreign, older-format or unsafe checkpoint.
    """
    return load_run_state(run_dir, device, checkpoint)[0]


def load_run_state(
    run_dir: Path | str, device: str | torch.device = "cpu", checkpoint: str = "last"
) -> tuple[Run, dict[str, Any]]:
    """:func:`load_run`, and the whole checkpoint it read (buffers and optimizer states too), from one read."""
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    ckpt_path = run_dir / "checkpoints" / f"{checkpoint}.pt"
    if not ckpt_path.exists() and not ckpt_path.is_symlink():
        raise ConfigError(f"no checkpoint {ckpt_path}")
    dev = resolve_device(device) if isinstance(device, str) else device
    state = read_checkpoint(ckpt_path, map_location=dev, within=run_dir)  # a FIFO or a device is refused
    family = make_family(cfg.env.family, **cfg.env.params)
    agent = get_algorithm(cfg.algo).agent.build(family.obs_dim, family.action_dim, cfg.agent, dev)
    check_state(state, _reference(cfg, family, agent), ckpt_path, *_limits(cfg), optimizer_shapes(agent))
    try:
        agent.load_weights(state["agent"])
        split = TaskSplit(np.asarray(state["split"]["train"]), np.asarray(state["split"]["test"]))
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint {ckpt_path} does not fit the run's config ({type(e).__name__}: {e})") from e
    agent.eval()
    return Run(run_dir, cfg, family, agent, split), state


def _reference(cfg: RunConfig, family: TaskFamily, agent: Agent) -> dict[str, Any]:
    """The parts of a fresh run's state that a checkpoint loaded for evaluation is checked against."""
    split = family.sample_tasks(np.random.default_rng(0), cfg.env.n_train_tasks, cfg.env.n_test_tasks)
    return {"agent": agent.full_state(), "split": {"train": split.train, "test": split.test}}


def _limits(cfg: RunConfig) -> tuple[int, int]:
    return cfg.collect.num_iterations, cfg.collect.num_train_steps_per_itr


def optimizer_shapes(agent: Agent) -> dict[str, list[tuple[int, ...]]]:
    """For each optimizer of ``agent``, the shape of each parameter in its ``state_dict`` numbering."""
    return {
        n: [tuple(p.shape) for g in getattr(agent, n).param_groups for p in g["params"]] for n in agent.optimizer_names
    }


class Adapter:
    """Online adaptation to one unknown task, as in PEARL's evaluation protocol.

    Acts with ``z`` drawn from the prior for the first ``num_exp_traj`` episodes, then from the agent's belief
    given all the context observed so far; ``z`` is redrawn at every :meth:`end_episode`. The reward passed to
    :meth:`observe` must be of the kind the run's context was trained with (``config.reward.context``).
    """

    def __init__(self, agent: Agent, num_exp_traj: int, deterministic: bool = True, seed: int = 0) -> None:
        self.agent = agent
        self.num_exp_traj = num_exp_traj
        self.deterministic = deterministic
        self.gen = torch.Generator(device=agent.device)
        self.gen.manual_seed(seed)
        self.reset()

    def reset(self) -> None:
        """Forget the task: empty context, prior latent."""
        self._belief = self.agent.online_belief(1)
        self._episode: list[tuple[np.ndarray, np.ndarray, float, np.ndarray]] = []
        self._pending: list[TorchTransitions] = []  # finished episodes not yet in the belief
        self.episodes = 0
        self.z = self.agent.prior(1).sample(self.gen)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Action ``[action_dim]`` in ``[-1, 1]`` for one observation ``[obs_dim]``."""
        o = torch.as_tensor(np.asarray(obs, np.float32), device=self.agent.device).unsqueeze(0)
        return self.agent.act(o, self.z, self.deterministic, self.gen).action[0].cpu().numpy()

    def observe(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray) -> None:
        """Add one transition to the context of the current episode."""
        self._episode.append((np.asarray(obs), np.asarray(action), float(reward), np.asarray(next_obs)))

    def _episode_context(self) -> TorchTransitions:
        """The current episode as ``[1, L, ...]`` context transitions (fields the belief does not read are 0)."""
        obs, action, reward, next_obs = (np.asarray(x, np.float32)[None] for x in zip(*self._episode, strict=True))
        zeros = np.zeros_like(reward)
        return Transitions(
            obs=obs,
            action=action,
            reward=reward,
            next_obs=next_obs,
            terminated=zeros,
            truncated=zeros,
            log_prob=zeros,
            pre_tanh=np.zeros_like(action),
        ).to_torch(self.agent.device)

    @torch.no_grad()
    def end_episode(self) -> None:
        """Close the episode: fold its transitions into the belief (after the exploration episodes), redraw z."""
        if self._episode:
            self._pending.append(self._episode_context())
        self._episode = []
        self.episodes += 1
        if self.episodes >= self.num_exp_traj:
            for ctx in self._pending:
                self._belief.observe(ctx, torch.ones(ctx.reward.shape, dtype=torch.bool, device=self.agent.device))
            self._pending = []
            self.z = self._belief.current().sample(self.gen)
        else:
            self.z = self.agent.prior(1).sample(self.gen)

    @property
    def posterior_mean(self) -> np.ndarray:
        """``[latent]`` mean of the current belief (PEARL: the posterior mean of z)."""
        return self._belief.current().mean[0].cpu().numpy()  # type: ignore[attr-defined]
