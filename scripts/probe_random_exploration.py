"""How often uniformly random actions solve a sparse goal family's tasks, per success radius, as JSON.

    .venv/bin/python scripts/probe_random_exploration.py --family reacher3d-goal-params --radii 0.1 0.2 0.3 0.35 0.4

For each radius the family is built with ``success_radius=r`` (and ``--params``), the same seeded train tasks are
played ``--episodes`` times each with actions ``U(-1, 1)``, and the share of episodes that the family's own
``episode_success`` counts as a success is reported, with the quantiles of the closest distance to the goal where
the family has a ``distance``. That share is what a sparse-reward learner sees before it has learnt anything: at 0
PEARL's critic never sees a reward (docs/drat.md, "3-D reacher"). The episodes are played once, from one seeded
generator, and every radius scores the same ones.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from metarelabel.envs import make_family


def probe(family: str, radii: list[float], episodes: int, seed: int, params: dict) -> dict:
    """``radii``: radius -> share of episodes that succeed. The episodes are played once; each radius's family
    scores the same transitions with its pure ``success`` (the radius changes what counts, not the dynamics)."""
    out: dict = {"family": family, "episodes_per_task": episodes, "seed": seed, "params": params, "radii": {}}
    fam = make_family(family, **{**params, "success_radius": radii[0]})
    tasks = fam.sample_tasks(np.random.default_rng(seed)).train
    env = fam.make_env(len(tasks))
    rng = np.random.default_rng(seed + 1)
    n, h = episodes * len(tasks), fam.horizon
    obs = np.zeros((n, h, fam.obs_dim), np.float32)  # rows: episode-major, then task
    act = np.zeros((n, h, fam.action_dim), np.float32)
    nxt = np.zeros_like(obs)
    valid = np.zeros((n, h), bool)
    for e in range(episodes):
        rows = slice(e * len(tasks), (e + 1) * len(tasks))
        o = env.reset(tasks, rng)
        alive = np.ones(len(tasks), bool)
        for t in range(h):
            a = rng.uniform(-1, 1, size=(len(tasks), fam.action_dim)).astype(np.float32)
            res = env.step(a)
            obs[rows, t], act[rows, t], nxt[rows, t], valid[rows, t] = o, a, res.next_obs, alive
            alive &= ~res.terminated
            if not alive.any():
                break
            o = res.next_obs
    goals = np.tile(tasks, (episodes, 1))[:, None, :]
    for r in radii:
        fam_r = make_family(family, **{**params, "success_radius": r})
        step_ok = np.asarray(fam_r.success(goals, obs, act, nxt), bool) & valid
        out["radii"][str(r)] = float(fam_r.episode_success(step_ok, valid).mean())
    out["n_episodes"] = int(valid.shape[0])
    if hasattr(fam, "distance"):
        d = np.where(valid, fam.distance(goals, nxt), np.inf).min(axis=1)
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
