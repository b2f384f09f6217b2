"""MIER's version of every family preset (REFERENCE Part B §1.4 and §1.6; ``docs/mier.md``).

:func:`mier_preset` takes the family preset as built for PEARL and the same config with MIER's sections, and
changes what MIER's reference does differently: the collection schedule (``num_steps_prior`` steps with phi0 to both
buffers, then the posterior steps with phi_T to the RL buffer only), the batches (``D_adapt`` and ``D_eval`` of equal
size), the model mode, and an evaluation that adapts on the phi0 trajectories before one more trajectory. The
``paper`` preset also takes the reference's env configs' epoch counts, per-family step counts and, for the
negated-joint families (``configs/envs/ood/``), its 256-256 actor and critics.
"""

from __future__ import annotations

import math
from dataclasses import replace

from metarelabel.config.schema import RunConfig
from metarelabel.envs.registry import make_family

ADAPT_STEPS = {"cheetah-vel": 200, "ant-negated-joints": 200, "cheetah-dir": 1000}
"""``num_sample_steps_for_adaptation`` of the reference's env configs where it is not 400: the size of ``D_adapt``
and ``D_eval`` and the evaluation's adaptation budget."""
COLLECT_STEPS = {"cheetah-dir": (1000, 1000)}
"""``(num_sample_steps_prior, num_sample_steps_updated_context)`` where they are not ``(400, 600)``."""
INITIAL_REPEATS = {"humanoid-dir": 1, "cheetah-dir": 2}
"""``initial_exploration_repeats`` of ``num_sample_steps_prior`` steps per train task (default 5)."""
EPOCHS = {
    "cheetah-vel": 400,
    "cheetah-dir": 500,
    "ant-dir": 600,
    "humanoid-dir": 200,
    "walker2d-params": 1000,
    "cheetah-negated-joints": 400,
    "ant-negated-joints": 600,
}
"""``num_train_epochs`` of the reference's env configs (``ant-dir``: 600 in both its benchmark and OOD configs)."""
SAC_256X2 = frozenset({"cheetah-negated-joints", "ant-negated-joints"})
"""Families whose reference config (``configs/envs/ood/``) has 256-256 actor and critic instead of 300-300-300. The
reference's ``ood/ant-dir.json`` and ``ood/walker-rand-params.json`` do too, but a preset cannot see ``env.params``
(the split is an override applied after it), so ``ant-dir`` and ``walker2d-params`` keep their benchmark configs'
300 x 3 and their OOD splits (``split="mier-ood"``) take ``agent.net_size=256 agent.n_layers=2`` (``docs/mier.md``;
the walker's OOD config otherwise repeats its benchmark schedule, with 40 / 20 tasks from the split)."""
REFERENCE_TASKS_SAMPLE = 5
"""``num_tasks_sample``: train tasks drawn per epoch (with replacement in the reference)."""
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
        adapt = ADAPT_STEPS.get(family, 400)
        prior, posterior = COLLECT_STEPS.get(family, (400, 600))
        fam = make_family(family, **cfg.env.params)
        n_train = cfg.env.n_train_tasks or fam.default_n_train
        # the reference draws 5 tasks with replacement; our trainer draws without, so a family of fewer train tasks
        # draws each once with 5 / n_train times the steps (the same data per epoch, as the PEARL presets do)
        n_sample = min(REFERENCE_TASKS_SAMPLE, n_train)
        scale = REFERENCE_TASKS_SAMPLE / n_sample
        if family in SAC_256X2:
            agent = replace(agent, net_size=256, n_layers=2)  # type: ignore[call-arg]
        collect = replace(
            c,
            num_iterations=EPOCHS.get(family, c.num_iterations),
            num_initial_steps=INITIAL_REPEATS.get(family, 5) * prior,
            num_tasks_sample=n_sample,
            num_steps_prior=round(scale * prior),
            num_steps_posterior=0,
            num_extra_rl_steps_posterior=round(scale * posterior),
            num_train_steps_per_itr=1000,
            meta_batch=10,
            batch_size=adapt,
            embedding_batch_size=adapt,
        )
        # evaluation: adapt on ceil(adapt / horizon) trajectories with phi0, then one trajectory with phi_T
        n_adapt = math.ceil(adapt / fam.horizon)
        eval_cfg = replace(e, num_exp_traj_eval=n_adapt, num_steps_per_eval=(n_adapt + 1) * fam.horizon)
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
