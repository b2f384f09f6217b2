"""Oracle tests of MIER's test-time extrapolation (``extrapolate.py``, Alg. 2) on a tiny model and the point robot:
the real/synthetic split of every SAC batch, the context's learning-rate schedule and the model's fine-tuning step
against a closed form, the context handed to relabeling and to SAC, that ``relabel = none`` never touches synthetic
data, and that every mode starts from the same adapted agent (per-task random streams)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from metarelabel import extrapolate as ex
from metarelabel.agents.mier import MierAgent, MierConfig
from metarelabel.collect import RolloutRng, rollout
from metarelabel.data.replay import TaskReplay
from metarelabel.envs.registry import make_family
from metarelabel.models.mier_model import MierModel
from tests.test_mier import one_thread  # noqa: F401  (autouse: one torch thread, as test_mier)

CPU = torch.device("cpu")
SMALL = ex.ExtrapolationConfig(adapt_steps=40, context_steps=4, model_steps=2, epochs=1, sac_steps_per_epoch=3,
                               relabel_interval=2, n_cross_tasks=2, rollout_batch_size=20, batch_size=20,
                               real_ratio=0.25)  # fmt: skip
"""Three SAC steps of ``sac_repeat`` (2) updates each, relabeling before steps 0 and 2."""


def setup(joint: bool = True, **agent_kw):
    """A tiny untrained MIER agent on the point robot, and a replay buffer of one episode per train task."""
    family = make_family("point-robot")
    split = family.sample_tasks(np.random.default_rng(0), 3, 2)
    cfg = MierConfig(context_dim=2, model_hidden=(8,), net_size=8, n_layers=1, joint_model=joint, **agent_kw)
    agent = MierAgent(family.obs_dim, family.action_dim, cfg, CPU, torch.Generator().manual_seed(0))
    buf = TaskReplay(3, 100, family.obs_dim, family.action_dim, family.reward_kinds)
    rng = RolloutRng(np.random.default_rng(1), torch.Generator().manual_seed(1))
    buf.add(np.arange(3), rollout(family.make_env(3), agent, split.train, agent.prior(3).sample(), family.horizon, rng))
    return agent, family, split, buf


class Recorder:
    """Wraps the calls of ``extrapolate.py`` that the tests watch, keeping what they were given.

    ``sac``: ``(agent, flat batch rows, phi)`` of each SAC update, with the agent's parameters at the first one;
    ``relabel``: ``(model, phi, task, mode)`` of each relabeling, whose synthetic rewards get ``MARK`` added;
    ``adapt``: ``(batch, lrs, phi)`` of each context adaptation; ``real``: the collected test-task data.
    """

    MARK = 1e6

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.sac: list[tuple[int, dict[str, torch.Tensor], torch.Tensor]] = []
        self.first_params: dict[int, dict[str, torch.Tensor]] = {}
        self.relabel: list[tuple[MierModel, torch.Tensor, np.ndarray, str]] = []
        self.adapt: list[tuple[object, list[float], torch.Tensor]] = []
        self.real: list[list] = []
        sac, relabel, adapt, collect = (
            MierAgent.sac_update,
            ex.model_relabel,
            MierModel.adapt,
            ex.collect_adaptation_data,
        )
        rec = self

        def sac_update(agent, rl, phi, generator=None):
            key = id(agent)
            if key not in rec.first_params:
                rec.first_params[key] = {k: v.detach().clone() for k, v in agent.state_dict().items()}
            rec.sac.append((key, {f: getattr(rl, f)[0].clone() for f in ex.TORCH_FIELDS}, phi.clone()))
            return sac(agent, rl, phi, generator)

        def model_relabel(model, phi, batch, task, mode, *args, **kw):
            rec.relabel.append((model, phi.clone(), np.array(task), mode))
            out = relabel(model, phi, batch, task, mode, *args, **kw)
            return replace(out, reward=out.reward + rec.MARK)

        def adapt_(model, batch, lrs, clip, phi=None):
            out = adapt(model, batch, lrs, clip, phi)
            rec.adapt.append((batch, list(lrs), out.clone()))
            return out

        def collect_(*args, **kw):
            eps = collect(*args, **kw)
            rec.real.append(eps)
            return eps

        monkeypatch.setattr(MierAgent, "sac_update", sac_update)
        monkeypatch.setattr(ex, "model_relabel", model_relabel)
        monkeypatch.setattr(MierModel, "adapt", adapt_)
        monkeypatch.setattr(ex, "collect_adaptation_data", collect_)

    def real_rows(self) -> torch.Tensor:
        """``[N, obs + action]`` of every collected test-task transition."""
        rows = [np.concatenate([e.obs[e.valid], e.action[e.valid]], -1) for eps in self.real for e in eps]
        return torch.as_tensor(np.concatenate(rows), dtype=torch.float32)


def is_real(rows: dict[str, torch.Tensor], real: torch.Tensor) -> torch.Tensor:
    """``[B]`` bool: the batch row is one of the collected test-task transitions."""
    x = torch.cat([rows["obs"], rows["action"]], -1)
    return (x[:, None, :] == real[None]).all(-1).any(-1)


def run_task(agent, family, split, buf, cfg, seed=0):
    rng, sample_rng = ex.task_rngs(seed, 0, CPU)
    return ex.extrapolate_task(agent, family, split.test[0], split.train, buf, cfg, ("dense",) * 3, rng, sample_rng)


@pytest.mark.parametrize(("ratio", "batch", "n_real"), [(0.05, 256, 12), (0.5, 7, 3), (0.0, 8, 0)])
def test_each_sac_batch_has_int_ratio_times_batch_real_rows_first_and_the_rest_synthetic(monkeypatch, ratio, batch,
                                                                                          n_real):  # fmt: skip
    """The reference's ``int(model_real_ratio * batch_size)``: 12 of 256 (rounding would give 13), 3 of 7."""
    agent, family, split, buf = setup()
    rec = Recorder(monkeypatch)
    run_task(agent, family, split, buf, replace(SMALL, real_ratio=ratio, batch_size=batch))
    assert len(rec.sac) == SMALL.sac_steps_per_epoch * SMALL.sac_repeat
    real = rec.real_rows()
    for _, rows, _ in rec.sac:
        assert rows["reward"].shape == (batch,)
        synthetic = rows["reward"] > Recorder.MARK / 2
        assert synthetic.tolist() == [False] * n_real + [True] * (batch - n_real)
        assert is_real(rows, real)[:n_real].all()


def test_relabel_none_trains_on_real_rows_only_and_never_relabels_or_samples_synthetic(monkeypatch):
    agent, family, split, buf = setup()
    rec = Recorder(monkeypatch)

    def refuse(*args, **kw):
        raise AssertionError("relabel = none drew synthetic data")

    monkeypatch.setattr(ex._Fifo, "sample", refuse)
    monkeypatch.setattr(ex._Fifo, "add", refuse)
    run_task(agent, family, split, buf, replace(SMALL, relabel="none"))
    assert rec.relabel == []
    assert len(rec.sac) == SMALL.sac_steps_per_epoch * SMALL.sac_repeat
    real = rec.real_rows()
    for _, rows, _ in rec.sac:
        assert rows["reward"].shape == (SMALL.batch_size,) and is_real(rows, real).all()


def reference_loss(cm, fit, phi, w: float) -> torch.Tensor:
    """The reference's fine-tuning loss, written out: per head, the mean over its dimensions and rows of
    ``(mu - y)^2 exp(-lv) + lv``, summed over heads, plus ``w (sum max_logvar - sum min_logvar)``."""
    mean, lv = cm(fit.obs, fit.action, phi)
    y = torch.cat([fit.reward[..., None], fit.next_obs - fit.obs], -1)[..., : mean.shape[-1]]
    per = (mean - y) ** 2 * torch.exp(-lv) + lv
    heads = [per[..., :1].mean()] + ([per[..., 1:].mean()] if mean.shape[-1] > 1 else [])
    return sum(heads) + w * (cm.max_logvar.sum() - cm.min_logvar.sum())


@pytest.mark.parametrize("joint", [True, False])
def test_context_schedule_fine_tuning_step_and_the_context_given_to_relabeling_and_sac(monkeypatch, joint):
    """The context takes ``fast_adapt_steps`` steps at ``fast_adapt_lr`` then the rest at a tenth of it; one
    fine-tuning step is Adam's first step at ``model_lr`` on the reference's loss, on the context model only
    (the separate mode's state model and phi0 are untouched); relabeling and every SAC update get that phi and the
    test task, and relabeling uses the fine-tuned model."""
    agent, family, split, buf = setup(joint, fast_adapt_lr=0.04, fast_adapt_steps=3, logvar_bound_weight=0.5)
    before = {k: v.detach().clone() for k, v in agent.model.named_parameters()}
    buffers = {k: v.clone() for k, v in agent.model.named_buffers()}
    rec = Recorder(monkeypatch)
    cfg = replace(SMALL, context_steps=5, model_steps=1, model_lr=3e-3)
    run_task(agent, family, split, buf, cfg)
    (fit, lrs, phi), *_ = rec.adapt
    assert lrs == pytest.approx([0.04] * 3 + [0.004] * 2, rel=1e-12)
    assert fit.obs.shape[:2] == (1, round(0.8 * rec.real_rows().shape[0]))
    # Adam's first step: p - lr * g / (|g| + eps), g the gradient of the reference's loss at phi
    ref = MierModel(family.obs_dim, family.action_dim, 2, (8,), joint=joint)
    ref.load_state_dict({**before, **buffers})
    cm = ref.context_model
    grads = torch.autograd.grad(reference_loss(cm, fit, phi, 0.5), list(cm.parameters()), allow_unused=True)
    expected = {f"context_model.{k}": p.detach() - 3e-3 * g / (g.abs() + 1e-8)
                for (k, p), g in zip(cm.named_parameters(), grads, strict=True) if g is not None}  # fmt: skip
    (first,) = rec.first_params.values()
    for k, v in before.items():
        torch.testing.assert_close(first[f"model.{k}"], expected.get(k, v), rtol=1e-5, atol=1e-7, msg=k)
    if not joint:
        assert all(torch.equal(first[f"model.{k}"], v) for k, v in before.items() if k.startswith("state_model."))
    # relabeling: the fine-tuned model, phi for each of the n_cross train tasks, the test task
    assert [r[3] for r in rec.relabel] == ["model", "model"]
    for model, rphi, task, _ in rec.relabel:
        tuned = {f"model.{k}": v for k, v in model.state_dict().items()}
        assert all(torch.equal(tuned[k], first[k]) for k in tuned)
        torch.testing.assert_close(rphi, phi.expand(SMALL.n_cross_tasks, -1), rtol=0, atol=0)
        np.testing.assert_array_equal(task, split.test[0])
    assert all(torch.equal(sphi, phi) for _, _, sphi in rec.sac)
    assert not torch.equal(phi, torch.zeros_like(phi))


def test_every_mode_starts_each_task_from_the_same_adapted_agent(monkeypatch):
    """Per-task streams: before its first SAC update, each test task has the same context and the same agent
    (model, policy, critics) whichever mode runs, the second task too, although the modes drew different numbers
    on the first one; the epoch-0 return and the validation NLLs agree."""
    agent, family, split, buf = setup()
    results, firsts, phis = {}, {}, {}
    for mode in ("model", "off_policy", "none"):
        rec = Recorder(monkeypatch)
        results[mode] = ex.extrapolate(agent, family, split.test, split.train, buf, replace(SMALL, relabel=mode),
                                       seed=3)  # fmt: skip
        firsts[mode] = list(rec.first_params.values())
        seen: dict[int, torch.Tensor] = {}
        for key, _, phi in rec.sac:
            seen.setdefault(key, phi)
        phis[mode] = list(seen.values())
        monkeypatch.undo()
    for mode in ("off_policy", "none"):
        assert len(firsts[mode]) == len(phis[mode]) == 2
        for task in range(2):
            torch.testing.assert_close(phis[mode][task], phis["model"][task], rtol=0, atol=0)
            a, b = firsts[mode][task], firsts["model"][task]
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), (mode, task)
        r, m = results[mode], results["model"]
        np.testing.assert_array_equal(r.returns[:, 0], m.returns[:, 0])
        for f in ("val_nll_phi0", "val_nll_context", "val_nll_model"):
            np.testing.assert_array_equal(getattr(r, f), getattr(m, f))
    # the two tasks are different experiments: their contexts differ
    assert not torch.equal(phis["model"][0], phis["model"][1])


def test_task_streams_depend_on_the_seed_and_the_task_index_only():
    a, sa = ex.task_rngs(5, 1, CPU)
    b, sb = ex.task_rngs(5, 1, CPU)
    c, sc = ex.task_rngs(5, 2, CPU)
    d, _ = ex.task_rngs(6, 1, CPU)
    draw = [(r.env.integers(1 << 30), int(torch.randint(1 << 30, (1,), generator=r.torch))) for r in (a, b, c, d)]
    assert draw[0] == draw[1] and len({draw[0], draw[2], draw[3]}) == 3
    assert sa.integers(1 << 30) == sb.integers(1 << 30) != sc.integers(1 << 30)
