"""MIER's version of every family preset (REFERENCE Part B §1.4 and §1.6; ``docs/mier.md``).

:func:`mier_preset` takes the family preset as built for PEARL and the same config with MIER's sections, and
changes what MIER's reference does differently: the collection schedule (``num_steps_prior`` steps with phi0 to both
buffers, then the posterior steps with phi_T to the RL buffer only), the batches (``D_adapt`` and ``D_eval`` of equal
size), the model mode, and an evaluation that adapts on the phi0 trajectories before one more trajectory.
"""

from __future__ import annotations

import math
from dataclasses import replace

from metarelabel.config.schema import RunConfig
from metarelabel.envs.registry import make_family

ADAPT_BATCH_200 = frozenset({"cheetah-vel", "ant-negated-joints"})
"""Families whose ``num_sample_steps_for_adaptation`` is 200 (the others': 400)."""
INITIAL_REPEATS = {"humanoid-dir": 1, "cheetah-dir": 2}
"""``initial_exploration_repeats`` of ``num_sample_steps_prior`` = 400 steps per train task (default 5)."""
EPOCHS = {"cheetah-vel": 400, "humanoid-dir": 200, "walker2d-params": 1000}
"""Meta-training epochs of the reference's env configs (other families keep PEARL's count)."""
CONTEXT_DIM = {"cheetah-negated-joints": 10}
"""Context sizes other than the default 5."""
FAST_MODEL_HIDDEN = (128, 128)
"""The model trunk of the CPU-sized ``fast`` presets (the paper's 4 x 200 costs most of a step on 2 cores)."""


def mier_preset(cfg: RunConfig, family_preset: RunConfig) -> RunConfig:
    """``cfg`` (the family preset with MIER's sections) adjusted to MIER's reference; ``family_preset`` is the same
    preset as built for PEARL (its ``agent.use_next_obs_in_context`` says whether the family's dynamics vary)."""
    family = cfg.env.family
    joint = bool(getattr(family_preset.agent, "use_next_obs_in_context", True))
    agent = replace(cfg.agent, joint_model=joint, context_dim=CONTEXT_DIM.get(family, 5))  # type: ignore[call-arg]
    c, e = cfg.collect, cfg.eval
    if cfg.preset == "paper":
        adapt = 200 if family in ADAPT_BATCH_200 else 400
        collect = replace(
            c,
            num_iterations=EPOCHS.get(family, c.num_iterations),
            num_initial_steps=INITIAL_REPEATS.get(family, 5) * 400,
            num_tasks_sample=5,
            num_steps_prior=400,
            num_steps_posterior=0,
            num_extra_rl_steps_posterior=600,
            num_train_steps_per_itr=1000,
            meta_batch=10,
            batch_size=adapt,
            embedding_batch_size=adapt,
        )
        # evaluation: adapt on ceil(adapt / horizon) trajectories with phi0, then one trajectory with phi_T
        horizon = make_family(family, **cfg.env.params).horizon
        n_adapt = math.ceil(adapt / horizon)
        eval_cfg = replace(e, num_exp_traj_eval=n_adapt, num_steps_per_eval=(n_adapt + 1) * horizon)
    else:  # CPU-sized: the family's fast budget with MIER's schedule and equal D_adapt / D_eval batches
        agent = replace(agent, model_hidden=FAST_MODEL_HIDDEN)  # type: ignore[call-arg]
        collect = replace(
            c,
            num_steps_posterior=0,
            num_extra_rl_steps_posterior=c.num_steps_posterior + c.num_extra_rl_steps_posterior,
            embedding_batch_size=c.batch_size,
        )
        eval_cfg = e
    return replace(cfg, agent=agent, collect=collect, eval=eval_cfg)
