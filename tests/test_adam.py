"""``agents/adam.py``: ``adam_step`` computes what ``torch.optim.Adam(fused=True).step()`` computes, bit for bit,
and falls back to ``optim.step()`` where it cannot tell that the two are the same."""

from __future__ import annotations

import pytest
import torch

from metarelabel.agents import adam as adam_mod
from metarelabel.agents.adam import adam_step


def _model_and_optim(**group1):
    torch.manual_seed(0)
    a, b = torch.nn.Linear(5, 7), torch.nn.Linear(7, 3)
    groups = [{"params": list(a.parameters()), "lr": 1e-2}, {"params": list(b.parameters()), "lr": 3e-3, **group1}]
    return (a, b), torch.optim.Adam(groups, betas=(0.8, 0.95), eps=1e-6, fused=True)


def _train(step, steps: int = 4, **group1):
    nets, opt = _model_and_optim(**group1)
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        x = torch.randn(11, 5, generator=g)
        opt.zero_grad(set_to_none=True)
        nets[1](nets[0](x).relu()).pow(2).sum().backward()
        step(opt)
    return [p.detach().clone() for n in nets for p in n.parameters()], opt


@pytest.mark.parametrize("group1", [{}, {"weight_decay": 0.1}])
def test_adam_step_equals_the_fused_optimizer_step_bit_for_bit(group1):
    ref, ref_opt = _train(lambda o: o.step(), **group1)
    got, got_opt = _train(adam_step, **group1)
    for p, q in zip(ref, got, strict=True):
        assert torch.equal(p, q)
    for (_, s), (_, t) in zip(ref_opt.state.items(), got_opt.state.items(), strict=True):
        assert float(s["step"]) == float(t["step"]) == 4.0
        assert torch.equal(s["exp_avg"], t["exp_avg"]) and torch.equal(s["exp_avg_sq"], t["exp_avg_sq"])


@pytest.fixture
def step_calls(monkeypatch) -> list[int]:
    """Counts the calls of ``torch.optim.Adam.step`` (the fallback) made by ``adam_step``."""
    calls: list[int] = []

    def counted(optim):
        calls.append(1)
        optim.step()  # through torch's wrapper, which runs the optimizer's hooks

    monkeypatch.setattr(adam_mod, "_optim_step", counted)
    return calls


def test_adam_step_calls_the_kernel_itself_once_the_state_exists(step_calls):
    """The first step (no state yet) goes through ``optim.step()``; the later ones do not."""
    _train(adam_step, steps=3)
    assert len(step_calls) == 1


@pytest.mark.parametrize("group1", [{"amsgrad": True}, {"maximize": True}])
def test_settings_the_direct_call_does_not_cover_take_optim_step(group1, step_calls):
    got, _ = _train(adam_step, steps=3, **group1)
    ref, _ = _train(lambda o: o.step(), steps=3, **group1)
    assert len(step_calls) == 3
    for p, q in zip(ref, got, strict=True):
        assert torch.equal(p, q)


def test_a_parameter_without_a_gradient_takes_optim_step():
    (a, b), opt = _model_and_optim()
    x = torch.randn(4, 5)
    for _ in range(2):
        opt.zero_grad(set_to_none=True)
        b(a(x)).sum().backward()
        adam_step(opt)
    opt.zero_grad(set_to_none=True)
    b(a(x)).sum().backward()
    b.bias.grad = None
    assert adam_mod.direct_calls(opt) is None
    before = b.bias.detach().clone()
    adam_step(opt)  # optim.step() skips the parameter without a gradient
    assert torch.equal(b.bias, before) and float(opt.state[b.bias]["step"]) == 2.0


def _two_steps(opt, params, x):
    for _ in range(2):
        opt.zero_grad(set_to_none=True)
        sum((p.double() * x[: p.numel()].reshape(p.shape)).sum() ** 2 for p in params).backward()
        adam_step(opt)


@pytest.mark.parametrize("case", ["step_pre_hook", "step_post_hook", "subclass", "tensor_lr", "mixed_dtypes"])
def test_what_the_direct_call_cannot_vouch_for_takes_optim_step(case, step_calls):
    """Hooks (the direct call would skip them), a subclass of Adam (its own ``step``), a tensor learning rate and
    parameters of two dtypes go through ``optim.step()`` on every step, and the hooks run."""
    params = [torch.nn.Parameter(torch.randn(3, 2)), torch.nn.Parameter(torch.randn(4))]
    if case == "mixed_dtypes":
        params[1] = torch.nn.Parameter(params[1].detach().double())
    cls = type("MyAdam", (torch.optim.Adam,), {}) if case == "subclass" else torch.optim.Adam
    lr = torch.tensor(1e-2) if case == "tensor_lr" else 1e-2
    opt = cls(params, lr=lr, fused=True)
    ran = []
    if case == "step_pre_hook":
        opt.register_step_pre_hook(lambda o, a, k: ran.append(1))
    if case == "step_post_hook":
        opt.register_step_post_hook(lambda o, a, k: ran.append(1))
    _two_steps(opt, params, torch.randn(6, dtype=torch.float64))
    assert len(step_calls) == 2 and adam_mod.direct_calls(opt) is None
    assert len(ran) == (2 if "hook" in case else 0)
