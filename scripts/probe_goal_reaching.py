"""Goal-conditioned competence of a trained point-robot run (docs/results/htr-point-robot.md), as JSON.

    .venv/bin/python scripts/probe_goal_reaching.py RUN [RUN ...]

For goals on full circles of radius 0.5, 1.0 and 1.5 (16 directions each), the encoder is given an ideal context:
the straight 20-step path from the origin to the goal, with the run's context reward under that goal. The policy
then acts deterministically from the posterior mean for 20 steps. Reported per radius: the share of goals whose
success disk the path enters, and the mean closest and final distances. A last block rolls out 300 latents drawn
from the prior and reports how far they end and how many distinct endpoints (rounded to 0.5) they reach.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import torch

from metarelabel.api import load_run
from metarelabel.collect import RolloutRng, rollout
from metarelabel.exploration import prior_trajectories


def probe(run_dir: str) -> dict:
    run = load_run(run_dir)
    fam, agent = run.family, run.agent
    if run.config.agent.use_next_obs_in_context or fam.obs_dim != 2:
        raise SystemExit(f"{run_dir}: the probe is for point-robot runs with (s, a, r) context")
    horizon, max_action, success = fam.horizon, fam.max_action, fam.success_radius
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    out: dict = {"run": run_dir, "algo": run.config.algo, "goals": {}}
    for radius in (0.5, 1.0, 1.5):
        g = (radius * np.stack([np.cos(angles), np.sin(angles)], -1)).astype(np.float32)
        pts = np.linspace(0, 1, horizon + 1)[:, None, None] * g[None]
        obs, nxt = pts[:-1].transpose(1, 0, 2), pts[1:].transpose(1, 0, 2)
        step = (nxt - obs) / max_action
        act = step / np.maximum(1.0, np.abs(step).max(-1, keepdims=True))
        r = fam.reward(g[:, None, :], obs, act, nxt, run.config.reward.context)
        ctx = torch.from_numpy(np.concatenate([obs, act, r[..., None]], -1).astype(np.float32))
        with torch.no_grad():
            z = agent.infer_posterior(ctx).mean
        rng = RolloutRng(np.random.default_rng(0), torch.Generator().manual_seed(0))
        eps = rollout(fam.make_env(len(g)), agent, g, z, horizon, rng, deterministic=True)
        path = np.concatenate([eps.obs[:, :1], eps.next_obs], axis=1)
        dist = np.linalg.norm(path - g[:, None], axis=-1)
        out["goals"][f"R={radius}"] = {
            "reached": float((dist.min(1) <= success).mean()),
            "closest_distance": float(dist.min(1).mean()),
            "final_distance": float(dist[:, -1].mean()),
        }
    end = prior_trajectories(run, n=300, seed=0)[:, -1]
    out["prior"] = {
        "end_radius_mean": float(np.linalg.norm(end, axis=-1).mean()),
        "distinct_endpoints": int(np.unique(np.round(end * 2) / 2, axis=0).shape[0]),
    }
    return out


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    print(json.dumps([probe(r) for r in argv], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
