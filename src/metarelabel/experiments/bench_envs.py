"""Environment throughput: simulated transitions per second of a family's batched env under random actions.

``python -m metarelabel.experiments.bench_envs [family ...]`` prints a JSON table of B = 1 and B = 16 for the given
families (default: every MuJoCo family of part A).
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from metarelabel.envs.registry import make_family

MUJOCO_FAMILIES: tuple[str, ...] = (
    "cheetah-vel",
    "cheetah-dir",
    "cheetah-negated-joints",
    "ant-dir",
    "ant-goal",
    "ant-goal-semicircle",
    "ant-negated-joints",
    "humanoid-dir",
    "hopper-params",
    "walker2d-params",
    "ant-goal-params-sparse",
    "point-robot",
    "point-robot-params",
    "wheeled-goal",
    "reacher3d-goal-params",
    "humanoid-goal-params-sparse",
)
"""Every task family but the far-goal alias of the point robot (MuJoCo and pure NumPy)."""


def env_throughput(family: str, n: int, steps: int, seed: int = 0) -> float:
    """Env steps per second of ``make_family(family).make_env(n)`` with uniform random actions.

    The clock covers ``reset`` and ``step`` (simulation, observation, every reward kind, success and termination),
    not the action sampling. Only transitions of live episodes count: terminated episodes are frozen and not
    simulated, and the batch is reset at the horizon or once every episode has terminated.

    Args:
        family: a family name (see :func:`metarelabel.envs.family_names`).
        n: batch size B (parallel episodes).
        steps: number of batched ``step`` calls to time.
        seed: seed of tasks, initial states and actions.

    Returns:
        Simulated transitions per second (``live transitions / elapsed seconds``).
    """
    fam = make_family(family)
    rng = np.random.default_rng(seed)
    train = fam.sample_tasks(rng).train
    tasks = train[rng.integers(len(train), size=n)]
    env = fam.make_env(n)
    actions = rng.uniform(-1.0, 1.0, size=(min(steps, 1000), n, fam.action_dim)).astype(np.float32)
    live = 0
    elapsed = 0.0
    t0 = time.perf_counter()
    env.reset(tasks, rng)
    alive = np.ones(n, dtype=bool)
    t = 0
    for k in range(steps):
        if t >= fam.horizon or not alive.any():
            env.reset(tasks, rng)
            alive[:] = True
            t = 0
        res = env.step(actions[k % len(actions)])
        live += int(alive.sum())
        alive &= ~res.terminated
        t += 1
    elapsed = time.perf_counter() - t0
    return live / elapsed


def main(argv: list[str] | None = None) -> int:
    """Print ``{family: {"B=1": steps/s, "B=16": steps/s}}`` as JSON."""
    import torch

    torch.set_num_threads(1)
    families = (argv if argv is not None else sys.argv[1:]) or list(MUJOCO_FAMILIES)
    out: dict[str, dict[str, float]] = {}
    for name in families:
        out[name] = {f"B={b}": round(env_throughput(name, b, steps=max(400, 6400 // b)), 1) for b in (1, 16)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
