"""How often uniformly random actions solve a sparse goal family's tasks, per success radius, as JSON.

    .venv/bin/python scripts/probe_random_exploration.py --family reacher3d-goal-params --radii 0.1 0.2 0.3 0.35 0.4

For each radius the family is built with ``success_radius=r`` (and ``--params``), the same seeded train tasks are
played ``--episodes`` times each with actions ``U(-1, 1)``, and the share of episodes that the family's own
``episode_success`` counts as a success is reported, with the quantiles of the closest distance to the goal where
the family has a ``distance``. That share is what a sparse-reward learner sees before it has learnt anything: at 0
PEARL's critic never sees a reward (docs/drat.md, "3-D reacher"). The actions and initial states are drawn from one
seeded generator per radius, so every radius sees the same episodes.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from metarelabel.envs import make_family


def probe(family: str, radii: list[float], episodes: int, seed: int, params: dict) -> dict:
    out: dict = {"family": family, "episodes_per_task": episodes, "seed": seed, "params": params, "radii": {}}
    """``radii``: radius -> share of episodes that succeed."""
    for r in radii:
        fam = make_family(family, **{**params, "success_radius": r})
        tasks = fam.sample_tasks(np.random.default_rng(seed)).train
        env = fam.make_env(len(tasks))
        rng = np.random.default_rng(seed + 1)
        hits, closest = [], []
        for _ in range(episodes):
            env.reset(tasks, rng)
            alive = np.ones(len(tasks), bool)
            step_ok = np.zeros((len(tasks), fam.horizon), bool)
            valid = np.zeros((len(tasks), fam.horizon), bool)
            dmin = np.full(len(tasks), np.inf)
            for t in range(fam.horizon):
                res = env.step(rng.uniform(-1, 1, size=(len(tasks), fam.action_dim)).astype(np.float32))
                valid[:, t] = alive
                step_ok[:, t] = res.success & alive
                if hasattr(fam, "distance"):
                    dmin = np.where(alive, np.minimum(dmin, fam.distance(tasks, res.next_obs)), dmin)
                alive &= ~res.terminated
                if not alive.any():
                    break
            hits.append(fam.episode_success(step_ok, valid))
            closest.append(dmin)
        out["radii"][str(r)] = float(np.concatenate(hits).mean())
        out["n_episodes"] = int(np.concatenate(hits).size)
        d = np.concatenate(closest)
        if np.isfinite(d).all():  # the same episodes at every radius: the same distances
            q = np.quantile(d, [0.0, 0.1, 0.5, 0.9])
            out["closest_distance_quantiles_0_10_50_90"] = [round(float(x), 4) for x in q]
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--family", required=True)
    p.add_argument("--radii", type=float, nargs="+", required=True)
    p.add_argument("--episodes", type=int, default=4, help="episodes per train task (default 4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--params", default="{}", help="other family constructor arguments, as JSON")
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error("--episodes must be >= 1")
    if any(r <= 0 for r in a.radii):
        p.error("every radius must be > 0")
    print(json.dumps(probe(a.family, a.radii, a.episodes, a.seed, json.loads(a.params)), indent=2))


if __name__ == "__main__":
    main()
