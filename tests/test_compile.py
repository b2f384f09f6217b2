"""``agent.compile`` (agents/fused.py, ``whole_step`` under ``torch.compile``) against the plain autograd step:
the same diagnostics, parameters and Adam moments, to float tolerance, over several steps, across a reload of the
state (a resumed run), with one graph shared by agents of the same shapes; and the in-graph Adam formula against
``torch.optim.Adam``."""

from __future__ import annotations

import copy
from dataclasses import replace

import pytest
import torch
from torch._dynamo.utils import counters

import metarelabel.agents.fused as fused_mod
from metarelabel.agents.pearl import PearlAgent
from metarelabel.config import AgentConfig
from metarelabel.config.schema import ConfigError
from tests.test_fused import _batch2, _perturb

CPU = torch.device("cpu")
KW = {"policy_pre_activation_reg": 0.3, "policy_mean_reg": 0.2, "policy_std_reg": 0.4, "kl_lambda": 0.5}


def _pair(seed: int = 0) -> tuple[PearlAgent, PearlAgent]:
    cfg = AgentConfig(latent_dim=3, net_size=16, n_layers=2, encoder_hidden=(16, 16), reward_scale=3.0, **KW)
    plain = PearlAgent(2, 2, cfg, CPU, torch.Generator().manual_seed(seed))
    comp = PearlAgent(2, 2, replace(cfg, compile=True), CPU, torch.Generator().manual_seed(seed))
    _perturb(plain, comp, seed=seed + 7)
    return plain, comp


def _compare(plain: PearlAgent, comp: PearlAgent) -> None:
    for (name, p), q in zip(plain.named_parameters(), comp.parameters(), strict=True):
        torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-6, msg=name)
    for name in ("critic_optim", "actor_optim"):
        sp, sc = getattr(plain, name).state_dict()["state"], getattr(comp, name).state_dict()["state"]
        for i in sp:
            assert float(sc[i]["step"]) == float(sp[i]["step"])
            for k in ("exp_avg", "exp_avg_sq"):
                atol = max(1e-9, 1e-5 * sp[i][k].abs().max().item())
                torch.testing.assert_close(sc[i][k], sp[i][k], rtol=1e-4, atol=atol, msg=f"{name} {i} {k}")


def _steps(plain: PearlAgent, comp: PearlAgent, batch, seeds) -> None:
    for s in seeds:
        info_p = plain.update(batch, torch.Generator().manual_seed(s))
        info_c = comp.update(batch, torch.Generator().manual_seed(s))
        assert list(info_c) == list(info_p)
        for k, v in info_p.items():
            torch.testing.assert_close(info_c[k], v, rtol=1e-5, atol=1e-6, msg=f"step {s}: {k}")


def test_compiled_steps_equal_the_plain_ones_through_a_reload_in_one_shared_graph(monkeypatch):
    calls = []
    real = fused_mod._compiled_step

    def spy():
        f = real()

        def counted(*a):
            calls.append(1)
            return f(*a)

        return counted

    monkeypatch.setattr(fused_mod, "_compiled_step", spy)
    torch._dynamo.reset()
    counters.clear()
    plain, comp = _pair()
    batch = _batch2(4)
    _steps(plain, comp, batch, range(4))
    assert len(calls) == 3, "the first step (no Adam state yet) is eager, the next three compiled"
    assert counters["stats"]["unique_graphs"] == 1
    _compare(plain, comp)

    # a resumed run: the state is loaded into fresh agents (new parameter and moment tensors)
    plain2, comp2 = _pair(seed=1)
    plain2.load_state_dict(plain.state_dict())
    comp2.load_state_dict(comp.state_dict())
    for name in ("critic_optim", "actor_optim"):
        getattr(plain2, name).load_state_dict(copy.deepcopy(getattr(plain, name).state_dict()))
        getattr(comp2, name).load_state_dict(copy.deepcopy(getattr(comp, name).state_dict()))
    _steps(plain2, comp2, batch, range(4, 6))
    assert len(calls) == 5
    _compare(plain2, comp2)
    assert counters["stats"]["unique_graphs"] == 1, "an agent of the same shapes reuses the compiled graph"


@pytest.mark.parametrize("weight_decay", [0.0, 0.05])
def test_the_in_graph_adam_formula_equals_torch_adam(weight_decay):
    """``fused._adam`` (run eagerly here) against ``torch.optim.Adam`` on the same gradients, two groups, 3 steps."""
    torch.manual_seed(0)
    params = [torch.randn(4, 3), torch.randn(3), torch.randn(2, 4)]
    ref = [p.clone().requires_grad_() for p in params]
    opt = torch.optim.Adam(
        [{"params": ref[:2], "lr": 1e-2}, {"params": ref[2:], "lr": 3e-3}],
        betas=(0.8, 0.95),
        eps=1e-6,
        weight_decay=weight_decay,
        foreach=False,
    )
    mine = [p.clone() for p in params]
    m = [torch.zeros_like(p) for p in params]
    v = [torch.zeros_like(p) for p in params]
    steps = [torch.zeros(()) for _ in params]
    g = torch.Generator().manual_seed(3)
    for _ in range(3):
        grads = [torch.randn(p.shape, generator=g) for p in params]
        for p, gr in zip(ref, grads, strict=True):
            p.grad = gr.clone()
        opt.step()
        for s in steps:
            s.add_(1)
        groups = [
            fused_mod.AdamGroup(mine[:2], m[:2], v[:2], steps[0], (1, 0), 1e-2, 0.8, 0.95, weight_decay, 1e-6),
            fused_mod.AdamGroup(mine[2:], m[2:], v[2:], steps[2], (2,), 3e-3, 0.8, 0.95, weight_decay, 1e-6),
        ]
        fused_mod._adam(groups, [grads[1], grads[0], grads[2]])  # grad_index picks each parameter's gradient
    for p, q in zip(ref, mine, strict=True):
        torch.testing.assert_close(q, p.detach(), rtol=1e-6, atol=1e-7)
    for i, p in enumerate(ref):
        torch.testing.assert_close(m[i], opt.state[p]["exp_avg"], rtol=1e-6, atol=1e-8)
        torch.testing.assert_close(v[i], opt.state[p]["exp_avg_sq"], rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"use_information_bottleneck": False}, "compile: needs use_information_bottleneck=true"),
        ({"precision": "bf16"}, "compile: needs precision=fp32"),
        ({"precision": "auto"}, "compile: needs precision=fp32"),
    ],
)
def test_compile_has_the_fused_steps_needs(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        AgentConfig(compile=True, **kw).check()


def test_compile_alone_takes_the_compiled_fused_step(monkeypatch):
    """``agent.compile=true`` implies the fused step: without ``fused=true`` its second step is the compiled one."""
    calls = []
    real = fused_mod._compiled_step
    monkeypatch.setattr(fused_mod, "_compiled_step", lambda: calls.append(1) or real())
    cfg = AgentConfig(latent_dim=3, net_size=16, n_layers=2, encoder_hidden=(16, 16), **KW)
    plain = PearlAgent(2, 2, cfg, CPU, torch.Generator().manual_seed(0))
    comp = PearlAgent(2, 2, replace(cfg, compile=True), CPU, torch.Generator().manual_seed(0))
    assert not comp.cfg.fused
    _steps(plain, comp, _batch2(4), range(2))
    assert len(calls) == 1
    _compare(plain, comp)


def test_compile_without_a_cpp_compiler_is_refused_before_any_work(monkeypatch):
    import torch._inductor.cpp_builder as cpp_builder

    def none():
        raise RuntimeError("no compiler")

    monkeypatch.setattr(cpp_builder, "get_cpp_compiler", none)
    cfg = AgentConfig(latent_dim=3, net_size=16, n_layers=2, encoder_hidden=(16, 16), compile=True)
    with pytest.raises(ConfigError, match="agent.compile: torch.compile on the CPU needs a C\\+\\+ compiler"):
        PearlAgent(2, 2, cfg, CPU)


def test_compiled_runs_log_the_plain_runs_losses_and_resume_exactly(tmp_path, monkeypatch):
    """Through the trainer: a compiled run's per-iteration losses equal the plain run's (iterations 2 and 3 are all
    compiled steps); a compiled run interrupted between two steps of iteration 2 and resumed writes the rows of the
    uninterrupted compiled run."""
    import csv
    import importlib
    import os
    import signal

    from metarelabel.train import TrainingInterrupted, train
    from tests.test_config_cli import tiny_config
    from tests.test_reliability import rows

    train_mod = importlib.import_module("metarelabel.train")  # the package re-exports the function `train`

    over = {"collect.num_iterations": "3", "collect.num_train_steps_per_itr": "10", "agent.n_layers": "2"}
    comp = {**over, "agent.compile": "true"}
    plain_run = train(tiny_config(**over), run_dir=tmp_path / "plain", quiet=True).run_dir
    comp_run = train(tiny_config(**comp), run_dir=tmp_path / "comp", quiet=True).run_dir
    with (plain_run / "progress.csv").open() as f, (comp_run / "progress.csv").open() as g:
        pairs = list(zip(csv.DictReader(f), csv.DictReader(g), strict=True))
    assert len(pairs) == 3
    for it, (p, c) in enumerate(pairs):
        for k in ("train/qf_loss", "train/vf_loss", "train/policy_loss", "train/kl_div", "train/z_var"):
            assert float(c[k]) == pytest.approx(float(p[k]), rel=1e-4, abs=1e-6), (it, k)

    real_step = train_mod.Trainer.train_step
    calls = {"n": 0}

    def step_then_signal(self):
        real_step(self)
        calls["n"] += 1
        if calls["n"] == 15:  # iteration 2, step 5 of 10
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(train_mod.Trainer, "train_step", step_then_signal)
    run = tmp_path / "resumed"
    with pytest.raises(TrainingInterrupted):
        train(tiny_config(**comp), run_dir=run, quiet=True)
    monkeypatch.setattr(train_mod.Trainer, "train_step", real_step)
    train(None, run_dir=run, resume=True, quiet=True)
    assert rows(run) == rows(comp_run)


def test_compile_on_a_gpu_without_triton_is_refused(monkeypatch):
    """Device-agnostic: the GPU branch of the check runs on any machine (triton's import made to fail)."""
    import sys

    monkeypatch.setitem(sys.modules, "triton", None)
    with pytest.raises(ConfigError, match="agent.compile: torch.compile on a GPU needs triton"):
        fused_mod.check_compile(torch.device("cuda"))


def test_a_step_under_a_dispatch_mode_runs_eagerly_and_counts_the_same_flops():
    """The bench counts a step's FLOPs under ``FlopCounterMode``, which torch.compile cannot trace: such a step takes
    the eager fused path (the same matmuls as the plain step) instead of failing."""
    from torch.utils.flop_counter import FlopCounterMode

    plain, comp = _pair()
    batch = _batch2(4)
    _steps(plain, comp, batch, range(2))  # the optimizers have state: the next step would be compiled
    flops = []
    for agent in (plain, comp):
        with FlopCounterMode(display=False) as fc:
            agent.update(batch, torch.Generator().manual_seed(9))
        flops.append(fc.get_total_flops())
    assert flops[0] > 0 and flops[1] == flops[0]
    _compare(plain, comp)
