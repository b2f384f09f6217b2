"""``optim.step()`` of a fused Adam without its Python overhead (docs/performance.md).

A gradient step takes two Adam steps, and ``torch.optim.Adam.step`` spends several times as long in Python (hooks,
grouping tensors by device and dtype, argument checks) as in the fused kernel it calls, which on the ``fast``
preset's small networks takes tens of microseconds. :func:`adam_step` makes the same two calls that
``torch.optim.Adam(fused=True).step()`` makes for each parameter group (``torch._foreach_add_`` of the step counts,
then ``torch._fused_adam_`` with the group's settings), on the optimizer's own state, so it computes the same
result bit for bit (``tests/test_adam.py``), and checkpoints and resumes are unchanged. It falls back to
``optim.step()`` whenever it cannot tell that the two are the same: the first step (the state does not exist yet),
a group that is not fused or uses amsgrad, maximize, capturable, differentiable or decoupled weight decay, a
tensor learning rate, a parameter without a gradient, or parameters on several devices or dtypes.
"""

from __future__ import annotations

import torch

_PLAIN_FLAGS = ("amsgrad", "maximize", "capturable", "differentiable", "decoupled_weight_decay")


def adam_step(optim: torch.optim.Optimizer) -> None:
    """``optim.step()``, through the fused kernel directly where that is provably the same (see the module)."""
    calls = direct_calls(optim)
    if calls is None:
        _optim_step(optim)
        return
    with torch.no_grad():
        _run(calls)


def _optim_step(optim: torch.optim.Optimizer) -> None:
    optim.step()


def _run(calls: list[tuple]) -> None:
    for group, params, grads, avgs, sqs, steps in calls:
        torch._foreach_add_(steps, 1)
        beta1, beta2 = group["betas"]
        torch._fused_adam_(
            params,
            grads,
            avgs,
            sqs,
            [],
            steps,
            amsgrad=False,
            lr=group["lr"],
            beta1=float(beta1),
            beta2=float(beta2),
            weight_decay=group["weight_decay"],
            eps=group["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )


def direct_calls(optim: torch.optim.Optimizer, need_grads: bool = True) -> list[tuple] | None:
    """Per parameter group ``(group, params, grads, exp_avgs, exp_avg_sqs, steps)``, the kernel's arguments, or None
    where ``optim.step()`` must run instead. ``need_grads=False``: the gradients are not checked (nor returned
    usefully); the caller supplies its own (agents/fused.py's compiled step)."""
    if type(optim) is not torch.optim.Adam or optim._optimizer_step_pre_hooks or optim._optimizer_step_post_hooks:
        return None
    calls = []
    kind = None
    for group in optim.param_groups:
        if not group.get("fused") or any(group.get(f) for f in _PLAIN_FLAGS) or torch.is_tensor(group["lr"]):
            return None
        params, grads, avgs, sqs, steps = [], [], [], [], []
        for p in group["params"]:
            state = optim.state.get(p)
            if (need_grads and p.grad is None) or not state or not torch.is_tensor(state.get("step")):
                return None
            if kind is None:
                kind = (p.device, p.dtype)
            if (p.device, p.dtype) != kind or (need_grads and p.grad.dtype != p.dtype):
                return None
            params.append(p)
            grads.append(p.grad)
            avgs.append(state["exp_avg"])
            sqs.append(state["exp_avg_sq"])
            steps.append(state["step"])
        if params:
            calls.append((group, params, grads, avgs, sqs, steps))
    return calls
