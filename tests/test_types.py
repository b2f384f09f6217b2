"""The experience containers: device transfer keeps every value, dtype and shape; optional fields stay None."""

from __future__ import annotations

import numpy as np
import torch

from metarelabel.data.types import (
    OPTIONAL_FILL,
    STEP_FIELDS,
    Episodes,
    MetaBatch,
    TorchTransitions,
    Transitions,
    context_tensor,
)


def transitions(rng: np.random.Generator, t: int = 2, b: int = 3, optional: bool = False) -> Transitions:
    def f(*shape: int, dtype=np.float64) -> np.ndarray:  # float64 and non-contiguous on purpose
        return np.asarray(rng.normal(size=(*shape, 2))[..., 0], dtype=dtype)

    extra = {"weight": f(t, b), "bootstrap": f(t, b), "history": f(t, b, 5)} if optional else {}
    return Transitions(
        obs=f(t, b, 4),
        action=f(t, b, 2),
        reward=f(t, b),
        next_obs=f(t, b, 4),
        terminated=(f(t, b) > 0),
        truncated=(f(t, b) > 0.5),
        log_prob=f(t, b),
        pre_tanh=f(t, b, 2),
        **extra,
    )


def test_transitions_to_torch_is_every_field_as_float32_on_the_device():
    rng = np.random.default_rng(0)
    for optional in (False, True):
        tr = transitions(rng, optional=optional)
        tt = tr.to_torch(torch.device("cpu"))
        assert isinstance(tt, TorchTransitions)
        for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh"):
            got, want = getattr(tt, name), getattr(tr, name)
            assert got.dtype == torch.float32 and got.device.type == "cpu" and got.is_contiguous()
            np.testing.assert_array_equal(got.numpy(), want.astype(np.float32))
        for name in ("weight", "bootstrap", "history"):
            if optional:
                np.testing.assert_array_equal(getattr(tt, name).numpy(), getattr(tr, name).astype(np.float32))
            else:
                assert getattr(tt, name) is None


def test_with_reward_replaces_only_the_reward():
    tr = transitions(np.random.default_rng(1), optional=True)
    r = np.full(tr.reward.shape, 7.0, np.float32)
    out = tr.with_reward(r)
    assert out.reward is r and tr.reward is not r
    for name in ("obs", "action", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh", "weight", "history"):
        assert getattr(out, name) is getattr(tr, name)


def test_meta_batch_to_torch_keeps_ids_tasks_and_flags():
    rng = np.random.default_rng(2)
    mb = MetaBatch(
        task_ids=np.array([3, 0], np.int32),
        tasks=np.array([[0.5, -1.25], [2.0, 0.0]], np.float64),
        relabeled=np.array([1, 0], np.int8),
        rl=transitions(rng),
        context=transitions(rng, b=5),
    )
    tb = mb.to_torch(torch.device("cpu"))
    assert tb.task_ids.dtype == torch.int64 and tb.task_ids.tolist() == [3, 0]
    assert tb.tasks.dtype == torch.float32 and tb.tasks.tolist() == [[0.5, -1.25], [2.0, 0.0]]
    assert tb.relabeled.dtype == torch.bool and tb.relabeled.tolist() == [True, False]
    np.testing.assert_array_equal(tb.rl.obs.numpy(), mb.rl.obs.astype(np.float32))
    np.testing.assert_array_equal(tb.context.reward.numpy(), mb.context.reward.astype(np.float32))
    assert tb.context.obs.shape == (2, 5, 4) and tb.rl.obs.shape == (2, 3, 4)


def test_context_tensor_layout_and_stored_fields():
    tt = transitions(np.random.default_rng(3)).to_torch(torch.device("cpu"))
    c = context_tensor(tt, use_next_obs=False)
    assert c.shape == (2, 3, 4 + 2 + 1)
    torch.testing.assert_close(c[..., :4], tt.obs)
    torch.testing.assert_close(c[..., 4:6], tt.action)
    torch.testing.assert_close(c[..., 6], tt.reward)
    c2 = context_tensor(tt, use_next_obs=True)
    assert c2.shape == (2, 3, 11)
    torch.testing.assert_close(c2[..., 7:], tt.next_obs)
    # what the replay stores per step, with its trailing size and storage dtype
    assert STEP_FIELDS == {
        "obs": ("obs", np.float32),
        "action": ("action", np.float32),
        "pre_tanh": ("action", np.float32),
        "next_obs": ("obs", np.float32),
        "terminated": ("scalar", np.bool_),
        "truncated": ("scalar", np.bool_),
        "log_prob": ("scalar", np.float32),
        "success": ("scalar", np.bool_),
    }
    assert OPTIONAL_FILL["weight"] == 1.0 and np.isnan(OPTIONAL_FILL["bootstrap"]) and OPTIONAL_FILL["history"] == 0
    v = np.array([[True, True, False], [True, False, False]])
    z = np.zeros((2, 3))
    ep = Episodes(z, z, z, {"dense": z}, z, v, v, z, v, v)
    assert ep.n == 2 and ep.lengths.tolist() == [2, 1]


def test_device_transfer_goes_to_the_given_device_and_keeps_each_optional_field():
    """``torch.device("meta")`` stands in for an accelerator on a CPU-only machine: every tensor must land on the
    device asked for. Optional fields are independent: a missing weight does not drop a given bootstrap."""
    rng = np.random.default_rng(4)
    meta = torch.device("meta")
    tr = transitions(rng, optional=True)
    part = Transitions(**{**vars(tr), "weight": None, "history": None})
    tt = part.to_torch(meta)
    assert tt.weight is None and tt.history is None and tt.bootstrap is not None
    assert all(getattr(tt, k).device == meta for k in ("obs", "reward", "bootstrap", "pre_tanh"))
    np.testing.assert_array_equal(part.to_torch(torch.device("cpu")).bootstrap.numpy(), tr.bootstrap.astype(np.float32))
    mb = MetaBatch(np.array([1]), np.zeros((1, 2)), np.array([False]), transitions(rng, t=1), transitions(rng, t=1))
    tb = mb.to_torch(meta)
    tensors = [tb.task_ids, tb.tasks, tb.relabeled, tb.rl.obs, tb.rl.action, tb.context.obs, tb.context.reward]
    assert all(t.device == meta for t in tensors)
