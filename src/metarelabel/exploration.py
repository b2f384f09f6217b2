"""Exploration behaviour of a trained agent: pre-adaptation trajectories with z drawn from the prior (HTR Fig. 6)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from metarelabel.api import Run, load_run
from metarelabel.collect import RolloutRng, rollout

if TYPE_CHECKING:
    from metarelabel.data.types import Episodes


def prior_episodes(run: Run, n: int = 300, seed: int = 0, deterministic: bool = True) -> tuple[np.ndarray, Episodes]:
    """``n`` episodes acting with ``z ~ N(0, I)`` (no context), as ``(tasks [n, task_dim], episodes)``.

    The episodes run under the run's test tasks (cycled), which only matters for families whose dynamics depend on
    the task; the point robot's do not.
    """
    fam = run.family
    tasks = run.split.test[np.arange(n) % len(run.split.test)]
    gen = torch.Generator(device=run.agent.device)
    gen.manual_seed(seed)
    rng = RolloutRng(np.random.default_rng(seed), gen)
    z = run.agent.prior(n).sample(gen)
    return tasks, rollout(fam.make_env(n), run.agent, tasks, z, fam.horizon, rng, deterministic=deterministic)


def prior_trajectories(run: Run, n: int = 300, seed: int = 0, deterministic: bool = True) -> np.ndarray:
    """States visited by the :func:`prior_episodes`: ``[n, horizon + 1, obs_dim]``."""
    _, eps = prior_episodes(run, n, seed, deterministic)
    return np.concatenate([eps.obs[:, :1], eps.next_obs], axis=1)


def plot_exploration(runs: dict[str, Path], out: Path, n: int = 300, seed: int = 0) -> None:
    """One panel per run: ``n`` prior trajectories (x-y of the first two obs dims) over the test goals.

    Args:
        runs: panel title -> run directory.
        out: PNG/PDF path.
        n: trajectories per panel.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2 * len(runs), 4.0))
    FigureCanvasAgg(fig)
    for i, (title, run_dir) in enumerate(runs.items()):
        run = load_run(run_dir)
        traj = prior_trajectories(run, n, seed)
        ax = fig.add_subplot(1, len(runs), i + 1)
        for t in traj:
            ax.plot(t[:, 0], t[:, 1], lw=0.5, alpha=0.35, color="tab:blue")
        radius = float(getattr(run.family, "success_radius", 0.2))
        for g in run.split.test:
            ax.add_patch(_circle(g[:2], radius))
        ax.set_title(title)
        ax.set_aspect("equal")
        lim = 1.15 * max(np.abs(run.split.test[:, :2]).max(), np.abs(traj[..., :2]).max())
        ax.set_xlim(-lim, lim)
        ax.set_ylim(min(-0.3 * lim, 1.1 * float(traj[..., 1].min())), lim)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=130)


def _circle(center: np.ndarray, radius: float):
    from matplotlib.patches import Circle

    return Circle((float(center[0]), float(center[1])), radius, color="grey", alpha=0.35, lw=0)
