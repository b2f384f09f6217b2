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

import numpy as np
import torch

from metarelabel.agents.pearl import PearlAgent
from metarelabel.agents.posterior import OnlinePosterior
from metarelabel.collect import RolloutRng
from metarelabel.config import RunConfig, from_dict
from metarelabel.envs.base import TaskFamily, TaskSplit
from metarelabel.envs.registry import make_family
from metarelabel.evaluate import AdaptationResult, evaluate_train_test
from metarelabel.utils import resolve_device


@dataclass
class Run:
    """A trained run loaded from its directory."""

    run_dir: Path
    config: RunConfig
    family: TaskFamily
    agent: PearlAgent
    split: TaskSplit

    def adapter(self, deterministic: bool | None = None, seed: int = 0) -> Adapter:
        """An :class:`Adapter` using this run's evaluation protocol (exploration trajectories, context reward)."""
        det = self.config.eval.deterministic if deterministic is None else deterministic
        return Adapter(self.agent, self.config.eval.num_exp_traj_eval, det, seed)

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
        """
        e = self.config.eval
        e = replace(
            e,
            num_evals=num_evals or e.num_evals,
            num_steps_per_eval=num_steps_per_eval or e.num_steps_per_eval,
            num_exp_traj_eval=e.num_exp_traj_eval if num_exp_traj_eval is None else num_exp_traj_eval,
            deterministic=e.deterministic if deterministic is None else deterministic,
        )
        rng = np.random.default_rng(seed)
        gen = torch.Generator(device=self.agent.device)
        gen.manual_seed(seed)
        if n_train_tasks is not None:
            e = replace(e, n_train_tasks=n_train_tasks)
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


def load_run(run_dir: Path | str, device: str | torch.device = "cpu", checkpoint: str = "last") -> Run:
    """Load a run's config, tasks and trained agent from ``run_dir/checkpoints/<checkpoint>.pt``."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    cfg = from_dict(json.loads(cfg_path.read_text()))
    ckpt_path = run_dir / "checkpoints" / f"{checkpoint}.pt"
    if not ckpt_path.exists():
        raise FileNotFoundError(f"no checkpoint {ckpt_path}")
    dev = resolve_device(device) if isinstance(device, str) else device
    state = torch.load(ckpt_path, map_location=dev, weights_only=False)
    family = make_family(cfg.env.family, **cfg.env.params)
    agent = PearlAgent(family.obs_dim, family.action_dim, cfg.agent, dev)
    agent.load_state_dict(state["agent"]["modules"])
    agent.eval()
    split = TaskSplit(np.asarray(state["split"]["train"]), np.asarray(state["split"]["test"]))
    return Run(run_dir, cfg, family, agent, split)


class Adapter:
    """Online adaptation to one unknown task, as in PEARL's evaluation protocol.

    Acts with ``z`` drawn from the prior for the first ``num_exp_traj`` episodes, then from the posterior over all
    the context observed so far; ``z`` is redrawn at every :meth:`end_episode`. The reward passed to
    :meth:`observe` must be of the kind the run's context was trained with (``config.reward.context``).
    """

    def __init__(self, agent: PearlAgent, num_exp_traj: int, deterministic: bool = True, seed: int = 0) -> None:
        self.agent = agent
        self.num_exp_traj = num_exp_traj
        self.deterministic = deterministic
        self.gen = torch.Generator(device=agent.device)
        self.gen.manual_seed(seed)
        self.reset()

    def reset(self) -> None:
        """Forget the task: empty context, prior latent."""
        cfg = self.agent.cfg
        self._post = OnlinePosterior(1, cfg.latent_dim, cfg.use_information_bottleneck, self.agent.device)
        self._episode: list[np.ndarray] = []
        self._pending: list[torch.Tensor] = []  # finished episodes not yet in the posterior
        self.episodes = 0
        self.z = self.agent.prior(1).sample(self.gen)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Action ``[action_dim]`` in ``[-1, 1]`` for one observation ``[obs_dim]``."""
        o = torch.as_tensor(np.asarray(obs, np.float32), device=self.agent.device).unsqueeze(0)
        a, _ = self.agent.act(o, self.z, self.deterministic, self.gen)
        return a[0].cpu().numpy()

    def observe(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray) -> None:
        """Add one transition to the context of the current episode."""
        parts = [np.asarray(obs, np.float32), np.asarray(action, np.float32), np.array([reward], np.float32)]
        if self.agent.cfg.use_next_obs_in_context:
            parts.append(np.asarray(next_obs, np.float32))
        self._episode.append(np.concatenate(parts))

    @torch.no_grad()
    def end_episode(self) -> None:
        """Close the episode: fold its transitions into the posterior (after the exploration episodes), redraw z."""
        if self._episode:
            ctx = torch.from_numpy(np.stack(self._episode)).to(self.agent.device).unsqueeze(0)
            self._pending.append(ctx)
        self._episode = []
        self.episodes += 1
        if self.episodes >= self.num_exp_traj:
            for ctx in self._pending:
                mask = torch.ones(ctx.shape[:2], dtype=torch.bool, device=ctx.device)
                self._post.add(self.agent.encoder(ctx), mask)
            self._pending = []
            self.z = self._post.posterior().sample(self.gen)
        else:
            self.z = self.agent.prior(1).sample(self.gen)

    @property
    def posterior_mean(self) -> np.ndarray:
        """``[latent]`` mean of the current posterior."""
        return self._post.posterior().mean[0].cpu().numpy()
