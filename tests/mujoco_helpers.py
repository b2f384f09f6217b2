"""Helpers shared by the randomised-dynamics tests."""

from __future__ import annotations

import numpy as np

from metarelabel.envs.mixins import RandParamsMixin


def contact_states(
    fam: RandParamsMixin, episodes: int = 8, steps: int = 300, fall_flat: bool = False
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Geom id -> a ``(qpos, qvel)`` of the base model in which that geom is in frictional contact (random rollouts).

    With ``fall_flat``, planar robots (families with ``nq``) start the last two episodes lying on their back / front.
    """
    import mujoco

    model = fam.base_model()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    found: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    depth: dict[int, float] = {}
    for ep in range(episodes):
        mujoco.mj_resetData(model, data)
        qpos, qvel = fam.initial_state(model, rng, 1)
        if fall_flat and ep >= episodes - 2 and hasattr(fam, "nq"):
            qpos[0, 2] = (-1.0) ** ep * 1.5
        data.qpos[:], data.qvel[:] = qpos[0], qvel[0]
        for _ in range(steps):
            data.ctrl[:] = rng.uniform(-1, 1, model.nu)
            mujoco.mj_step(model, data, nstep=fam.frame_skip)
            mujoco.mj_forward(model, data)
            for c in data.contact[: data.ncon]:
                for g in (int(c.geom1), int(c.geom2)):
                    if c.dim > 1 and c.dist < depth.get(g, 0.0):  # deepest frictional penetration: carries force
                        depth[g] = float(c.dist)
                        found[g] = (data.qpos.copy(), data.qvel.copy())
    return found


def step_state(model: object, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray, nstep: int) -> np.ndarray:
    """``[qpos, qvel]`` after ``nstep`` physics steps from a given state and control."""
    import mujoco

    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:], data.ctrl[:] = qpos, qvel, ctrl
    mujoco.mj_step(model, data, nstep=nstep)
    return np.concatenate([data.qpos, data.qvel])
