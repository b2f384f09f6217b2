"""``paper`` and ``fast`` presets of the MuJoCo locomotion families (merged into ``config.presets.PRESETS``).

``paper`` applies oyster's per-env JSON deltas (REFERENCE Part A §2b) to the defaults; families oyster has no config
for (negated joints, the semicircle ant) take the deltas of the closest oyster env. Task counts are left to the
family (``None`` = the paper's counts for the chosen ``split``), except HTR's families (``ant-goal-semicircle``,
``wheeled-goal``), whose presets set HTR's 100 train / 100 test tasks (§5.1). DRaT's families keep "the
hyper-parameters about meta-RL the same as those in PEARL's source code": oyster's config of the same robot and
goal task where there is one (``ant-goal``, ``humanoid-dir``, ``sparse-point-robot``), PEARL's defaults where
there is none (the 3-D reacher). Deviations, all documented in ``docs/envs.md``:

* two-task families (``cheetah-dir``, ``ant-dir``): oyster draws its 5 tasks per iteration *with* replacement from
  the 2 tasks; our trainer draws without replacement, so ``num_tasks_sample = 2`` with 2.5x the steps per task
  (the same data per iteration);
* families whose task changes the dynamics (negated joints) put ``s'`` into the context
  (``use_next_obs_in_context``), as oyster does for its rand-params envs.

``fast`` keeps each family's protocol on a CPU-sized budget: 128x2 networks, ``meta_batch`` 8, batch 128, fewer
gradient steps per iteration, fewer iterations and fewer train tasks (``ant-goal-semicircle``: also 30 test tasks,
its count before the HTR split, so that evaluation stays a small share of the run). ``fast`` keeps the ``fan_in``
initialisation it was sized and measured with (``FAST_INIT``; rlkit's, the ``paper`` presets', is unmeasured on
these budgets). ``cheetah-vel`` ``fast`` is sized to show learning in about 20-30 minutes on 2 cores
(``docs/envs.md``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

from metarelabel.config.presets_point_robot import FAST_INIT, HTR_TASKS, point_robot_fast, point_robot_paper
from metarelabel.config.schema import RunConfig

Preset = Callable[[RunConfig], RunConfig]

_SPARSE: dict[str, Any] = {"rl": "sparse", "context": "sparse", "eval": "sparse"}
"""The ``reward`` section of a sparse-only run (PEARL-sparse, HTR, DRaT's sparse family)."""


def _set(cfg: RunConfig, **sections: dict[str, Any]) -> RunConfig:
    """``replace`` several sections: ``_set(cfg, collect={...}, eval={...})``."""
    return replace(cfg, **{name: replace(getattr(cfg, name), **values) for name, values in sections.items()})


# --------------------------------------------------------------------------------------------- paper


def cheetah_vel_paper(cfg: RunConfig) -> RunConfig:
    """oyster ``cheetah-vel``: 100/30 tasks, 2000 initial, 400 prior / 0 posterior / 600 extra, 1 eval of 600
    steps with 2 exploration trajectories, embedding batch 100; defaults otherwise (2000 steps, H = 200)."""
    return _set(
        cfg,
        collect={
            "num_initial_steps": 2000,
            "num_steps_prior": 400,
            "num_steps_posterior": 0,
            "num_extra_rl_steps_posterior": 600,
            "embedding_batch_size": 100,
        },
        eval={"num_evals": 1, "num_steps_per_eval": 600, "num_exp_traj_eval": 2},
    )


def cheetah_dir_paper(cfg: RunConfig) -> RunConfig:
    """oyster ``cheetah-dir``: 2 tasks, meta-batch 4, 2000 initial, 1000 prior / 1000 extra per draw (5 draws with
    replacement = 2 tasks x 2500 here), 4 evals of 600 steps, 2 exploration trajectories, embedding batch 256."""
    return _set(
        cfg,
        collect={
            "meta_batch": 4,
            "num_initial_steps": 2000,
            "num_tasks_sample": 2,
            "num_steps_prior": 2500,
            "num_steps_posterior": 0,
            "num_extra_rl_steps_posterior": 2500,
            "embedding_batch_size": 256,
        },
        eval={"num_evals": 4, "num_steps_per_eval": 600, "num_exp_traj_eval": 2},
    )


def ant_dir_paper(cfg: RunConfig) -> RunConfig:
    """oyster ``ant-dir``: 2 tasks, meta-batch 4, 2000 initial, 400 prior / 600 extra per draw (= 2 tasks x
    1000 / 1500 here), 4000 gradient steps, 4 evals of 600 steps, 2 exploration trajectories, embedding 256."""
    return _set(
        cfg,
        collect={
            "meta_batch": 4,
            "num_initial_steps": 2000,
            "num_tasks_sample": 2,
            "num_steps_prior": 1000,
            "num_steps_posterior": 0,
            "num_extra_rl_steps_posterior": 1500,
            "num_train_steps_per_itr": 4000,
            "embedding_batch_size": 256,
        },
        eval={"num_evals": 4, "num_steps_per_eval": 600, "num_exp_traj_eval": 2},
    )


def ant_goal_paper(cfg: RunConfig) -> RunConfig:
    """oyster ``ant-goal``: 150/30 tasks, meta-batch 10, 2000 initial, 400 prior / 600 extra, 4000 gradient steps,
    1 eval of 600 steps, 2 exploration trajectories, embedding batch 256, KL weight 1."""
    return _set(
        cfg,
        agent={"kl_lambda": 1.0},
        collect={
            "meta_batch": 10,
            "num_initial_steps": 2000,
            "num_steps_prior": 400,
            "num_steps_posterior": 0,
            "num_extra_rl_steps_posterior": 600,
            "num_train_steps_per_itr": 4000,
            "embedding_batch_size": 256,
        },
        eval={"num_evals": 1, "num_steps_per_eval": 600, "num_exp_traj_eval": 2},
    )


def ant_goal_semicircle_paper(cfg: RunConfig) -> RunConfig:
    """HTR's sparse ant (PEARL-sparse baseline): ``ant-goal``'s deltas with HTR's meta-batch 16 (A.2), sparse
    rewards for RL, context and evaluation, and HTR's 100 train / 100 test tasks (§5.1). HTR's oracle is
    ``reward.rl=dense`` (dense critic; context and evaluation stay sparse)."""
    cfg = ant_goal_paper(cfg)
    return _set(
        cfg,
        env={"n_train_tasks": HTR_TASKS[0], "n_test_tasks": HTR_TASKS[1]},
        collect={"meta_batch": 16},
        reward=_SPARSE,
    )


def humanoid_dir_paper(cfg: RunConfig) -> RunConfig:
    """oyster ``humanoid-dir``: 100/30 tasks, 2000 initial, 400 prior / 600 extra, 4000 gradient steps, 1 eval of
    600 steps, 2 exploration trajectories, embedding batch 256."""
    return _set(
        cfg,
        collect={
            "num_initial_steps": 2000,
            "num_steps_prior": 400,
            "num_steps_posterior": 0,
            "num_extra_rl_steps_posterior": 600,
            "num_train_steps_per_itr": 4000,
            "embedding_batch_size": 256,
        },
        eval={"num_evals": 1, "num_steps_per_eval": 600, "num_exp_traj_eval": 2},
    )


def cheetah_negated_joints_paper(cfg: RunConfig) -> RunConfig:
    """MIER's PEARL baseline on negated joints (10/10 tasks): ``cheetah-vel``'s deltas, ``s'`` in the context."""
    cfg = cheetah_vel_paper(cfg)
    return _set(cfg, agent={"use_next_obs_in_context": True})


def ant_negated_joints_paper(cfg: RunConfig) -> RunConfig:
    """MIER's PEARL baseline on the negated-joint ant (35/15 tasks): ``humanoid-dir``-style ant deltas (4000
    gradient steps, embedding 256), ``s'`` in the context."""
    cfg = humanoid_dir_paper(cfg)
    return _set(cfg, agent={"use_next_obs_in_context": True})


def hopper_params_paper(cfg: RunConfig) -> RunConfig:
    """oyster ``hopper-rand-params``: PEARL's defaults with ``s'`` in the context (40/10 tasks from the family)."""
    return _set(cfg, agent={"use_next_obs_in_context": True})


def walker2d_params_paper(cfg: RunConfig) -> RunConfig:
    """oyster ``walker-rand-params``: PEARL's defaults with ``s'`` in the context (40/10 tasks from the family)."""
    return _set(cfg, agent={"use_next_obs_in_context": True})


def ant_goal_params_sparse_paper(cfg: RunConfig) -> RunConfig:
    """DRaT's Ant-Goal-Params-Sparse ("all the hyper-parameters about meta-RL the same as those in PEARL's source
    code"): oyster ``ant-goal``'s deltas (meta-batch 10; not HTR's 16), sparse reward for RL, context and
    evaluation, ``s'`` in the context (the dynamics vary); task counts from the family (100 / 30)."""
    return _set(ant_goal_paper(cfg), agent={"use_next_obs_in_context": True}, reward=_SPARSE)


def point_robot_params_paper(cfg: RunConfig) -> RunConfig:
    """DRaT's Point-Robot-Params: oyster ``sparse-point-robot`` (the ``point-robot`` paper preset), sparse reward
    everywhere, ``s'`` in the context."""
    cfg = point_robot_paper(cfg)
    return _set(
        cfg,
        agent={"use_next_obs_in_context": True},
        reward=_SPARSE,
    )


def point_robot_params_fast(cfg: RunConfig) -> RunConfig:
    """The ``point-robot`` fast preset, sparse reward everywhere, ``s'`` in the context."""
    cfg = point_robot_fast(cfg)
    return _set(
        cfg,
        agent={"use_next_obs_in_context": True},
        reward=_SPARSE,
    )


DRAT_DENSE_GOAL: tuple[float, float] = (0.0, 1.0)
"""The one goal of DRaT's dense Point-Robot-Params (the apex of PEARL's goal half-circle; the paper gives none)."""
_DENSE: dict[str, Any] = {"rl": "dense", "context": "dense", "eval": "dense"}


def _dynamics_only(cfg: RunConfig) -> RunConfig:
    """DRaT's Fig. 3 setting of Point-Robot-Params: only the dynamics vary (one fixed goal), dense reward."""
    return _set(cfg, env={"params": {**cfg.env.params, "fixed_goal": DRAT_DENSE_GOAL}}, reward=_DENSE)


def point_robot_params_dense_paper(cfg: RunConfig) -> RunConfig:
    """DRaT's dense-family Point-Robot-Params (§5.2, Fig. 3): ``paper``'s protocol with one fixed goal
    (:data:`DRAT_DENSE_GOAL`) and dense reward for RL, context and evaluation; only mass and damping vary."""
    return _dynamics_only(point_robot_params_paper(cfg))


def point_robot_params_dense_fast(cfg: RunConfig) -> RunConfig:
    """CPU-sized :func:`point_robot_params_dense_paper`: ``fast``'s sizes, one fixed goal, dense reward."""
    return _dynamics_only(point_robot_params_fast(cfg))


def wheeled_goal_paper(cfg: RunConfig) -> RunConfig:
    """HTR's sparse wheeled robot (PEARL-sparse baseline): oyster has no wheeled config and HTR uses "all other
    PEARL hyperparameters as in the PEARL baselines", so ``ant-goal-semicircle``'s deltas (ant-goal's, meta-batch
    16, sparse everywhere, 100 / 100 tasks). ``reward.rl=dense`` is HTR's oracle."""
    return ant_goal_semicircle_paper(cfg)


def reacher3d_goal_params_paper(cfg: RunConfig) -> RunConfig:
    """DRaT's 3-D reaching arm ("PEARL's hyperparameters"; oyster has no such env): PEARL's defaults, sparse reward
    for RL, context and evaluation, ``s'`` in the context (the dynamics vary)."""
    return _set(
        cfg,
        agent={"use_next_obs_in_context": True},
        reward=_SPARSE,
    )


def humanoid_goal_params_sparse_paper(cfg: RunConfig) -> RunConfig:
    """DRaT's Humanoid-Goal-Params-Sparse ("PEARL's hyperparameters"): oyster ``humanoid-dir``'s deltas, sparse
    reward for RL, context and evaluation, ``s'`` in the context (the dynamics vary)."""
    return _set(
        humanoid_dir_paper(cfg),
        agent={"use_next_obs_in_context": True},
        reward=_SPARSE,
    )


# --------------------------------------------------------------------------------------------- fast


def _fast(cfg: RunConfig, *, iterations: int, train_steps: int, initial: int) -> RunConfig:
    """The CPU-sized variant of a paper preset: smaller nets and batches, same collection protocol, ``fan_in``
    initialisation."""
    lr = 5e-4
    c = cfg.collect
    return _set(
        cfg,
        agent={
            "net_size": 128,
            "n_layers": 2,
            "encoder_hidden": (128, 128),
            "policy_lr": lr,
            "qf_lr": lr,
            "vf_lr": lr,
            "context_lr": lr,
            "init": FAST_INIT,
        },
        collect={
            "num_iterations": iterations,
            "num_initial_steps": initial,
            "num_train_steps_per_itr": train_steps,
            "meta_batch": min(c.meta_batch, 8),
            "batch_size": 128,
            "embedding_batch_size": min(c.embedding_batch_size, 128),
            "replay_buffer_size": 100_000,
        },
        eval={"every": 5, "num_evals": 1},
    )


def _fast_preset(
    paper: Preset, *, n_train: int | None, iterations: int, train_steps: int, initial: int, n_test: int | None = None
) -> Preset:
    def preset(cfg: RunConfig) -> RunConfig:
        cfg = _fast(paper(cfg), iterations=iterations, train_steps=train_steps, initial=initial)
        if n_train is not None:
            cfg = _set(cfg, env={"n_train_tasks": n_train})
        return _set(cfg, env={"n_test_tasks": n_test}) if n_test is not None else cfg

    preset.__name__ = paper.__name__.replace("_paper", "_fast")
    preset.__doc__ = (
        f"CPU-sized ``{paper.__name__}``: 128x2 nets, meta-batch <= 8, batch 128, {iterations} iterations x "
        f"{train_steps} gradient steps, {initial} initial steps per task"
        + (f", {n_train} train tasks" if n_train is not None else "")
        + (f", {n_test} test tasks" if n_test is not None else "")
        + "."
    )
    return preset


cheetah_vel_fast = _fast_preset(cheetah_vel_paper, n_train=40, iterations=80, train_steps=750, initial=1000)
cheetah_dir_fast = _fast_preset(cheetah_dir_paper, n_train=None, iterations=40, train_steps=500, initial=1000)
ant_dir_fast = _fast_preset(ant_dir_paper, n_train=None, iterations=40, train_steps=500, initial=1000)
ant_goal_fast = _fast_preset(ant_goal_paper, n_train=40, iterations=60, train_steps=500, initial=1000)
ant_goal_semicircle_fast = _fast_preset(
    ant_goal_semicircle_paper, n_train=40, n_test=30, iterations=60, train_steps=500, initial=1000
)
humanoid_dir_fast = _fast_preset(humanoid_dir_paper, n_train=40, iterations=60, train_steps=500, initial=1000)
cheetah_negated_joints_fast = _fast_preset(
    cheetah_negated_joints_paper, n_train=None, iterations=60, train_steps=500, initial=1000
)
ant_negated_joints_fast = _fast_preset(
    ant_negated_joints_paper, n_train=None, iterations=60, train_steps=500, initial=1000
)

hopper_params_fast = _fast_preset(hopper_params_paper, n_train=None, iterations=60, train_steps=500, initial=1000)
walker2d_params_fast = _fast_preset(walker2d_params_paper, n_train=None, iterations=60, train_steps=500, initial=1000)
ant_goal_params_sparse_fast = _fast_preset(
    ant_goal_params_sparse_paper, n_train=40, iterations=60, train_steps=500, initial=1000
)
wheeled_goal_fast = _fast_preset(wheeled_goal_paper, n_train=40, iterations=60, train_steps=500, initial=1000)
reacher3d_goal_params_fast = _fast_preset(
    reacher3d_goal_params_paper, n_train=40, iterations=60, train_steps=500, initial=1000
)
humanoid_goal_params_sparse_fast = _fast_preset(
    humanoid_goal_params_sparse_paper, n_train=40, iterations=60, train_steps=500, initial=1000
)

MUJOCO_PRESETS: dict[str, dict[str, Preset]] = {
    "cheetah-vel": {"paper": cheetah_vel_paper, "fast": cheetah_vel_fast},
    "cheetah-dir": {"paper": cheetah_dir_paper, "fast": cheetah_dir_fast},
    "cheetah-negated-joints": {"paper": cheetah_negated_joints_paper, "fast": cheetah_negated_joints_fast},
    "ant-dir": {"paper": ant_dir_paper, "fast": ant_dir_fast},
    "ant-goal": {"paper": ant_goal_paper, "fast": ant_goal_fast},
    "ant-goal-semicircle": {"paper": ant_goal_semicircle_paper, "fast": ant_goal_semicircle_fast},
    "ant-negated-joints": {"paper": ant_negated_joints_paper, "fast": ant_negated_joints_fast},
    "humanoid-dir": {"paper": humanoid_dir_paper, "fast": humanoid_dir_fast},
    "hopper-params": {"paper": hopper_params_paper, "fast": hopper_params_fast},
    "walker2d-params": {"paper": walker2d_params_paper, "fast": walker2d_params_fast},
    "ant-goal-params-sparse": {"paper": ant_goal_params_sparse_paper, "fast": ant_goal_params_sparse_fast},
    "point-robot-params": {
        "paper": point_robot_params_paper,
        "fast": point_robot_params_fast,
        "dense": point_robot_params_dense_paper,
        "dense-fast": point_robot_params_dense_fast,
    },
    "wheeled-goal": {"paper": wheeled_goal_paper, "fast": wheeled_goal_fast},
    "reacher3d-goal-params": {"paper": reacher3d_goal_params_paper, "fast": reacher3d_goal_params_fast},
    "humanoid-goal-params-sparse": {
        "paper": humanoid_goal_params_sparse_paper,
        "fast": humanoid_goal_params_sparse_fast,
    },
}
"""Family -> ``{"paper": fn, "fast": fn}`` (``point-robot-params`` also ``dense``, ``dense-fast``: DRaT's dense family),
merged into :data:`metarelabel.config.presets.PRESETS`."""
