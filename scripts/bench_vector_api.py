"""Step time of the library's batched env against Gymnasium's vector API over the same family (docs/libraries.md).

For a family, ``n`` episodes of ``horizon`` steps are played ``reps`` times with random actions, three ways:
``family.make_env(n)`` (one numpy step for all episodes), ``gymnasium.vector.SyncVectorEnv`` of ``n``
:class:`~metarelabel.envs.FamilyEnv` (Gymnasium's vector API over single episodes), and, for the point robot, the
same through :class:`~metarelabel.envs.GymTaskFamily`'s ``SyncVectorEnv`` of Pendulum-v1 for scale. Prints
microseconds per batched step as JSON.

    python scripts/bench_vector_api.py [--family point-robot] [--n 16] [--reps 50]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import gymnasium as gym
import numpy as np

from metarelabel.envs import FamilyEnv, GymTaskFamily, make_family


def per_step_us(reset, step, n: int, action_dim: int, horizon: int, reps: int) -> float:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(reps, horizon, n, action_dim)).astype(np.float32)
    reset()
    step(actions[0, 0])  # warm-up
    t0 = time.perf_counter()
    for r in range(reps):
        reset()
        for t in range(horizon):
            step(actions[r, t])
    return 1e6 * (time.perf_counter() - t0) / (reps * horizon)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--family", default="point-robot")
    p.add_argument("--n", type=int, default=16)
    p.add_argument("--reps", type=int, default=50)
    args = p.parse_args(argv)
    fam = make_family(args.family)
    tasks = fam.sample_tasks(np.random.default_rng(0)).train[: args.n]
    n = len(tasks)
    env = fam.make_env(n)
    out: dict[str, float | int | str] = {"family": args.family, "n": n, "horizon": fam.horizon}
    out["batched_env_us"] = per_step_us(
        lambda: env.reset(tasks, np.random.default_rng(0)), env.step, n, fam.action_dim, fam.horizon, args.reps
    )
    vec = gym.vector.SyncVectorEnv([lambda t=t: FamilyEnv(make_family(args.family), task=t) for t in tasks])
    out["gymnasium_sync_vector_us"] = per_step_us(
        lambda: vec.reset(seed=0), vec.step, n, fam.action_dim, fam.horizon, args.reps
    )
    pend = GymTaskFamily(env_id="Pendulum-v1", tasks=[{"g": g} for g in np.linspace(2, 12, n)], horizon=fam.horizon)
    penv = pend.make_env(n)
    out["gym_task_family_pendulum_us"] = per_step_us(
        lambda: penv.reset(pend.tasks, np.random.default_rng(0)), penv.step, n, 1, fam.horizon, args.reps
    )
    print(json.dumps({k: round(v, 1) if isinstance(v, float) else v for k, v in out.items()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
