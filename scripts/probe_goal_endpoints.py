"""Where a trained goal-reaching run's policy goes when its context holds no reward, as JSON.

    .venv/bin/python scripts/probe_goal_endpoints.py RUN [RUN ...] [--n 200]

A sparse-reward learner that has never been rewarded adapts on a context whose rewards are all zero, so what it does
at test time is what it does under latents drawn from the prior. For ``--n`` episodes under the run's test tasks
(cycled) with ``z ~ N(0, I)``, acting deterministically, the script reports the goal each episode ends on (the
family's ``hindsight_goal`` of its last transition: the robot's position on the goal families), as the mean
endpoint, the spread (mean distance to that mean), the distance travelled from the start, the mean distance to
the episode's own goal and to the centroid of the test goals, and the share of episodes that ever succeeded.

A policy that learnt one goal-agnostic behaviour ends near one point (small spread); one that minimises its
expected distance to an unknown goal ends near the goals' centroid, which lies inside the goal semicircle, where no
goal's success region may reach.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from metarelabel.api import load_run
from metarelabel.exploration import prior_episodes


def probe(run_dir: str, n: int = 200, seed: int = 0) -> dict:
    run = load_run(run_dir)
    fam = run.family
    if "hindsight_goal" not in fam.capabilities:
        raise SystemExit(f"{run_dir}: {fam.name} has no hindsight goal, so no endpoint names a goal")
    k = getattr(fam, "goal_dim", fam.task_dim)
    tasks, eps = prior_episodes(run, n, seed, deterministic=True)
    last = eps.valid.sum(1) - 1
    rows = np.arange(n)
    end = fam.hindsight_goal(tasks, eps.obs[rows, last], eps.action[rows, last], eps.next_obs[rows, last])[:, :k]
    start = fam.hindsight_goal(tasks, eps.obs[:, 0], eps.action[:, 0], eps.obs[:, 0])[:, :k]
    mean = end.mean(0)
    centroid = run.split.test[:, :k].mean(0)
    return {
        "run": run_dir,
        "algo": run.config.algo,
        "episodes": n,
        "endpoint_mean": [round(float(x), 4) for x in mean],
        "endpoint_spread": float(np.linalg.norm(end - mean, axis=-1).mean()),
        "travelled": float(np.linalg.norm(end - start, axis=-1).mean()),
        "distance_to_own_goal": float(np.linalg.norm(end - tasks[:, :k], axis=-1).mean()),
        "distance_to_goal_centroid": float(np.linalg.norm(end - centroid, axis=-1).mean()),
        "goal_centroid": [round(float(x), 4) for x in centroid],
        "success_share": float(fam.episode_success(eps.success, eps.valid).mean()),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--n", type=int, default=200, help="episodes per run (default 200)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.n < 1:
        p.error("--n must be >= 1")
    print(json.dumps([probe(r, a.n, a.seed) for r in a.runs], indent=2))


if __name__ == "__main__":
    main()
