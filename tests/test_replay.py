"""Oracle tests for :class:`metarelabel.data.TaskReplay`.

Every stored step is tagged ``obs[..., 0] = task * TAG + a`` where ``a`` is the step's absolute index within
its task (counting from the task's last clear), so any sampled value says exactly which task and step it came
from.
"""

from __future__ import annotations

from collections import Counter, deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from metarelabel.data import Episodes, TaskReplay, Transitions
from metarelabel.data.replay import PooledTaskReplay

TAG = 100_000
OBS_DIM, ACT_DIM = 3, 2


def dense_of(tag: np.ndarray) -> np.ndarray:
    return -tag.astype(np.float32)


def sparse_of(tag: np.ndarray) -> np.ndarray:
    return (tag % 7).astype(np.float32)


def make_episodes(
    task_ids: list[int], lengths: list[int], counters: dict[int, int], horizon: int | None = None
) -> Episodes:
    """Episodes whose valid steps carry consecutive absolute tags per task (``counters`` advances).

    Steps after the valid prefix are padding filled with junk, which must never be stored.
    """
    n = len(task_ids)
    horizon = max([*lengths, 1]) if horizon is None else horizon
    tag = np.full((n, horizon), -1.0)
    for i, (t, ln) in enumerate(zip(task_ids, lengths, strict=True)):
        c = counters.get(t, 0)
        tag[i, :ln] = t * TAG + c + np.arange(ln)
        counters[t] = c + ln
    valid = np.arange(horizon)[None, :] < np.asarray(lengths)[:, None]
    obs = np.zeros((n, horizon, OBS_DIM), np.float32)
    obs[..., 0] = tag
    obs[..., 1] = np.asarray(task_ids)[:, None]
    next_obs = obs + 0.5
    action = np.stack([tag, -tag], axis=-1).astype(np.float32)
    last = np.asarray(lengths)[:, None] - 1 == np.arange(horizon)[None, :]
    full = (np.asarray(lengths) == horizon)[:, None]
    return Episodes(
        obs=obs,
        action=action,
        pre_tanh=(3.0 * action).astype(np.float32),
        rewards={"dense": dense_of(tag), "sparse": sparse_of(tag)},
        next_obs=next_obs.astype(np.float32),
        terminated=last & ~full,  # shorter episodes ended early by termination
        truncated=last & full,  # full-length episodes were cut by the horizon
        log_prob=(tag / 10.0).astype(np.float32),
        success=(tag.astype(np.int64) % 2 == 0) & valid,
        valid=valid,
    )


def tags(batch: Transitions) -> np.ndarray:
    return np.asarray(batch.obs[..., 0]).astype(np.int64)


def filled(n_tasks: int = 3, capacity: int = 1000, lengths: tuple[int, ...] = (5, 3, 7)) -> TaskReplay:
    buf = TaskReplay(n_tasks, capacity, OBS_DIM, ACT_DIM, initial_capacity=4)
    counters: dict[int, int] = {}
    for _ in range(3):
        ids = list(range(n_tasks))
        buf.add(np.array(ids), make_episodes(ids, [lengths[t % len(lengths)] for t in ids], counters))
    return buf


# ---------------------------------------------------------------------------------------------- construction


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_tasks": 0},
        {"capacity": -1},
        {"obs_dim": 0},
        {"action_dim": 1.5},
        {"initial_capacity": 0},
        {"reward_kinds": ()},
        {"reward_kinds": ("dense", "dense")},
    ],
)
def test_constructor_validates(kwargs: dict) -> None:
    args = {"n_tasks": 2, "capacity": 10, "obs_dim": 2, "action_dim": 2} | kwargs
    with pytest.raises(ValueError):
        TaskReplay(**args)


def test_add_validates() -> None:
    buf = TaskReplay(2, 10, OBS_DIM, ACT_DIM)
    ep = make_episodes([0], [3], {}, horizon=4)
    with pytest.raises(ValueError, match="task_ids"):
        buf.add(np.array([2]), ep)
    with pytest.raises(ValueError, match="obs"):
        buf.add(np.array([0, 1]), ep)
    with pytest.raises(ValueError, match="prefix"):
        buf.add(np.array([0]), Episodes(**{**ep.__dict__, "valid": np.array([[True, False, True, False]])}))
    with pytest.raises(ValueError, match="sparse"):
        buf.add(np.array([0]), Episodes(**{**ep.__dict__, "rewards": {"dense": ep.rewards["dense"]}}))
    assert buf.total_steps_added == 0 and buf.sizes.sum() == 0


# ---------------------------------------------------------------------------------------------- sampling


def test_sample_shapes_dtypes_and_per_task_isolation() -> None:
    buf = filled()
    np.testing.assert_array_equal(buf.sizes, [15, 9, 21])
    assert buf.total_steps_added == 45
    rng = np.random.default_rng(0)
    task_ids = np.array([2, 0, 1, 0])
    batch = buf.sample(task_ids, 500, rng)
    assert batch.obs.shape == (4, 500, OBS_DIM) and batch.action.shape == (4, 500, ACT_DIM)
    for f in ("reward", "terminated", "truncated", "log_prob"):
        assert getattr(batch, f).shape == (4, 500)
        assert getattr(batch, f).dtype == np.float32
    t = tags(batch)
    np.testing.assert_array_equal(t // TAG, np.broadcast_to(task_ids[:, None], t.shape))
    # Every stored step of each task shows up (500 draws from <= 21 values), and nothing else does.
    for row, task in enumerate(task_ids):
        assert set((t[row] % TAG).tolist()) == set(range(buf.size(int(task))))
    # Fields of one sampled row come from the same stored step.
    np.testing.assert_array_equal(batch.next_obs, batch.obs + 0.5)
    np.testing.assert_array_equal(batch.action[..., 0], batch.obs[..., 0])
    np.testing.assert_allclose(batch.log_prob, batch.obs[..., 0] / 10.0, rtol=1e-6)
    np.testing.assert_array_equal(batch.pre_tanh, 3.0 * batch.action)
    np.testing.assert_array_equal(batch.reward, dense_of(t))
    assert batch.weight is None and batch.bootstrap is None  # optional fields: not given by the buffer


def test_reward_kind_selects_array() -> None:
    buf = filled()
    ids = np.array([0, 1, 2])
    dense = buf.sample(ids, 64, np.random.default_rng(3), reward_kind="dense")
    sparse = buf.sample(ids, 64, np.random.default_rng(3), reward_kind="sparse")
    np.testing.assert_array_equal(dense.obs, sparse.obs)  # same draws
    np.testing.assert_array_equal(dense.reward, dense_of(tags(dense)))
    np.testing.assert_array_equal(sparse.reward, sparse_of(tags(sparse)))
    ctx = buf.sample_context(ids, 64, np.random.default_rng(3), reward_kind="sparse")
    np.testing.assert_array_equal(ctx.reward, sparse.reward)
    with pytest.raises(ValueError, match="dense"):
        buf.sample(ids, 4, np.random.default_rng(0), reward_kind="goal")


def test_sample_deterministic_for_seed() -> None:
    buf = filled()
    ids = np.array([0, 2, 2, 1])
    a = buf.sample(ids, 32, np.random.default_rng(7))
    b = buf.sample(ids, 32, np.random.default_rng(7))
    c = buf.sample(ids, 32, np.random.default_rng(8))
    for f in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert not np.array_equal(a.obs, c.obs)
    ea, ma = buf.sample_episodes(ids, np.random.default_rng(5))
    eb, mb = buf.sample_episodes(ids, np.random.default_rng(5))
    np.testing.assert_array_equal(ea.obs, eb.obs)
    np.testing.assert_array_equal(ma, mb)


def test_empty_task_raises() -> None:
    buf = TaskReplay(3, 10, OBS_DIM, ACT_DIM)
    buf.add(np.array([0]), make_episodes([0], [4], {}))
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"\[1, 2\]"):
        buf.sample(np.array([0, 1, 2]), 4, rng)
    with pytest.raises(ValueError, match=r"\[2\]"):
        buf.sample_episodes(np.array([2]), rng)
    assert buf.sample(np.array([0]), 4, rng).obs.shape == (1, 4, OBS_DIM)


# ------------------------------------------------------------------------------------------ ring and episodes


def test_ring_wraparound_keeps_most_recent() -> None:
    buf = TaskReplay(2, 10, OBS_DIM, ACT_DIM, initial_capacity=2)
    counters: dict[int, int] = {}
    for _ in range(4):  # task 0: episodes [0, 4), [4, 8), [8, 12), [12, 16)
        buf.add(np.array([0, 1]), make_episodes([0, 1], [4, 1], counters))
    assert buf.size(0) == 10 and buf.size(1) == 4 and buf.allocated_slots == 10
    assert buf.n_episodes(0) == 2 and buf.n_episodes(1) == 4
    t = tags(buf.sample(np.array([0]), 2000, np.random.default_rng(0)))
    assert set(t.ravel().tolist()) == set(range(6, 16))
    batch, mask = buf.sample_episodes(np.zeros(200, np.int64), np.random.default_rng(1))
    assert mask.shape == (200, 4) and mask.all()
    starts = set(tags(batch)[:, 0].tolist())
    assert starts == {8, 12}  # [4, 8) lost steps 4 and 5 to the ring, so it is no longer a whole episode
    np.testing.assert_array_equal(tags(batch) - tags(batch)[:, :1], np.broadcast_to(np.arange(4), (200, 4)))


def test_episode_longer_than_capacity() -> None:
    buf = TaskReplay(1, 5, OBS_DIM, ACT_DIM, initial_capacity=2)
    counters: dict[int, int] = {}
    buf.add(np.array([0]), make_episodes([0], [3], counters))
    buf.add(np.array([0]), make_episodes([0], [8], counters))  # absolute [3, 11): only [6, 11) fits
    assert buf.size(0) == 5 and buf.n_episodes(0) == 0
    sampled = tags(buf.sample(np.array([0]), 500, np.random.default_rng(0)))
    assert set(sampled.ravel().tolist()) == set(range(6, 11))
    with pytest.raises(ValueError, match="whole episodes"):
        buf.sample_episodes(np.array([0]), np.random.default_rng(0))
    buf.add(np.array([0]), make_episodes([0], [2], counters))
    assert buf.n_episodes(0) == 1
    batch, mask = buf.sample_episodes(np.array([0]), np.random.default_rng(0))
    np.testing.assert_array_equal(tags(batch)[0], [11, 12])


def test_sample_episodes_exact_contiguous_episodes_with_early_termination() -> None:
    buf = TaskReplay(2, 100, OBS_DIM, ACT_DIM, initial_capacity=3)
    counters: dict[int, int] = {}
    buf.add(np.array([0, 1, 0]), make_episodes([0, 1, 0], [6, 2, 3], counters, horizon=6))
    buf.add(np.array([1]), make_episodes([1], [6], counters, horizon=6))
    expected = {0: {0: 6, 6: 3}, 1: {0: 2, 2: 6}}  # task -> {absolute start: length}
    ids = np.array([0, 1] * 100)
    batch, mask = buf.sample_episodes(ids, np.random.default_rng(0))
    assert batch.obs.shape == (200, 6, OBS_DIM) and mask.shape == (200, 6)
    seen: dict[int, set[int]] = {0: set(), 1: set()}
    t = tags(batch)
    for i, task in enumerate(ids.tolist()):
        n = int(mask[i].sum())
        assert mask[i, :n].all() and not mask[i, n:].any()
        start = int(t[i, 0] - task * TAG)
        assert expected[task][start] == n
        seen[task].add(start)
        np.testing.assert_array_equal(t[i, :n], task * TAG + start + np.arange(n))
        np.testing.assert_array_equal(batch.reward[i, :n], dense_of(t[i, :n]))
        # Terminal flags at the last valid step; padding is zero everywhere.
        assert batch.terminated[i, n - 1] == float(n < 6) and batch.truncated[i, n - 1] == float(n == 6)
        assert batch.terminated[i, : n - 1].sum() == 0
        for f in ("obs", "action", "next_obs", "reward", "terminated", "truncated", "log_prob", "pre_tanh"):
            assert not np.any(getattr(batch, f)[i, n:])
    assert seen == {0: {0, 6}, 1: {0, 2}}  # uniform choice reaches every whole episode
    # max_len pads or truncates.
    short, smask = buf.sample_episodes(np.array([0, 1]), np.random.default_rng(0), max_len=2)
    assert short.obs.shape == (2, 2, OBS_DIM) and smask.all()
    long, lmask = buf.sample_episodes(np.array([1]), np.random.default_rng(0), "sparse", max_len=9)
    assert long.obs.shape == (1, 9, OBS_DIM) and lmask.sum() in (2, 6)
    np.testing.assert_array_equal(long.reward[lmask], sparse_of(tags(long)[lmask]))


def test_repeated_task_ids_in_one_add_keep_row_order() -> None:
    buf = TaskReplay(2, 100, OBS_DIM, ACT_DIM)
    ep = make_episodes([1, 0, 1, 1], [2, 3, 4, 1], {})
    buf.add(np.array([1, 0, 1, 1]), ep)
    assert buf.n_episodes(1) == 3 and buf.size(1) == 7
    slots = np.arange(7)[None, :]
    one = np.array([1])
    np.testing.assert_array_equal(buf.gather_field("obs", one, slots)[0, :, 0], TAG + np.arange(7))
    np.testing.assert_array_equal(buf.gather_field("ep_start", one, slots)[0], [0, 0, 2, 2, 2, 2, 6])
    np.testing.assert_array_equal(buf.gather_field("ep_len", one, slots)[0], [2, 2, 4, 4, 4, 4, 1])
    start, length = buf.episode_index(np.full(300, 1), np.random.default_rng(0))
    assert set(zip(start.tolist(), length.tolist(), strict=True)) == {(0, 2), (2, 4), (6, 1)}


# --------------------------------------------------------------------------------------- memory, clear, state


def test_growth_follows_data_and_respects_capacity() -> None:
    buf = TaskReplay(4, 20, OBS_DIM, ACT_DIM, initial_capacity=4)
    counters: dict[int, int] = {}
    history = [(buf.allocated_slots, buf.nbytes)]
    for _ in range(8):
        buf.add(np.array([2]), make_episodes([2], [3], counters))
        history.append((buf.allocated_slots, buf.nbytes))
    allocs = [a for a, _ in history]
    assert allocs[0] == 4 and max(allocs) == 20
    assert sorted(set(allocs)) == [4, 8, 16, 20]
    # nbytes changes exactly when the slot axis grows, and linearly in its length (plus a fixed episode log).
    nbytes = dict(history)
    assert len(set(nbytes.values())) == 4
    per_slot = (nbytes[8] - nbytes[4]) / 4
    assert per_slot > 0
    assert nbytes[16] - nbytes[4] == 12 * per_slot and nbytes[20] - nbytes[4] == 16 * per_slot
    assert buf.size(2) == 20 and buf.sizes.sum() == 20
    small = TaskReplay(4, 20, OBS_DIM, ACT_DIM, initial_capacity=1024)
    assert small.allocated_slots == 20  # initial allocation is capped by capacity


def test_clear_only_named_tasks() -> None:
    buf = filled(n_tasks=4)
    before = buf.sizes.copy()
    buf.clear([1, 3])
    np.testing.assert_array_equal(buf.sizes, [before[0], 0, before[2], 0])
    assert buf.n_episodes(1) == 0 and buf.n_episodes(0) == 3
    with pytest.raises(ValueError):
        buf.sample(np.array([3]), 2, np.random.default_rng(0))
    t = tags(buf.sample(np.array([0, 2]), 200, np.random.default_rng(0)))
    assert set((t[1] % TAG).tolist()) == set(range(before[2]))
    buf.clear(0)
    assert buf.size(0) == 0
    # A cleared task refills from scratch; stale slots never leak back.
    counters = {1: 500}
    buf.add(np.array([1]), make_episodes([1], [2], counters))
    assert buf.size(1) == 2 and buf.n_episodes(1) == 1
    assert set(tags(buf.sample(np.array([1]), 100, np.random.default_rng(0))).ravel().tolist()) == {
        TAG + 500,
        TAG + 501,
    }


def test_state_dict_roundtrip() -> None:
    buf = TaskReplay(3, 12, OBS_DIM, ACT_DIM, initial_capacity=2)
    counters: dict[int, int] = {}
    rng = np.random.default_rng(0)
    for _ in range(10):
        ids = rng.integers(0, 3, size=2)
        buf.add(ids, make_episodes(ids.tolist(), rng.integers(1, 5, size=2).tolist(), counters))
    buf.clear([2])
    state = buf.state_dict()
    assert all(isinstance(v, np.ndarray | int) for v in state.values())
    other = TaskReplay(3, 12, OBS_DIM, ACT_DIM)
    other.load_state_dict(state)
    state2 = other.state_dict()
    assert state.keys() == state2.keys()
    for k in state:
        np.testing.assert_array_equal(state[k], state2[k], err_msg=k)
    assert other.nbytes == buf.nbytes and other.total_steps_added == buf.total_steps_added
    ids = np.array([0, 1, 0])
    a, b = buf.sample(ids, 16, np.random.default_rng(1)), other.sample(ids, 16, np.random.default_rng(1))
    np.testing.assert_array_equal(a.obs, b.obs)
    ea, _ = buf.sample_episodes(ids, np.random.default_rng(2))
    eb, _ = other.sample_episodes(ids, np.random.default_rng(2))
    np.testing.assert_array_equal(ea.obs, eb.obs)
    # Mutating the loaded buffer leaves the saved state untouched.
    other.add(np.array([0]), make_episodes([0], [3], counters))
    assert not np.array_equal(state["count"], other.state_dict()["count"])
    with pytest.raises(ValueError, match="capacity"):
        TaskReplay(3, 13, OBS_DIM, ACT_DIM).load_state_dict(state)
    with pytest.raises(ValueError, match="reward kinds"):
        TaskReplay(3, 12, OBS_DIM, ACT_DIM, reward_kinds=("dense",)).load_state_dict(state)


# ---------------------------------------------------------------------------------------------- property test

_op = st.one_of(
    st.tuples(
        st.just("add"),
        st.lists(st.tuples(st.integers(0, 2), st.integers(0, 9)), min_size=1, max_size=5),
    ),
    st.tuples(st.just("clear"), st.lists(st.integers(0, 2), min_size=1, max_size=2)),
)


@pytest.mark.parametrize("layout", [TaskReplay, PooledTaskReplay])
@settings(max_examples=60, deadline=None)
@given(capacity=st.integers(1, 12), initial=st.integers(1, 4), ops=st.lists(_op, min_size=1, max_size=12))
def test_matches_deque_model(layout: type[TaskReplay], capacity: int, initial: int, ops: list) -> None:
    n_tasks = 3
    buf = layout(n_tasks, capacity, OBS_DIM, ACT_DIM, initial_capacity=initial)
    steps = [deque(maxlen=capacity) for _ in range(n_tasks)]  # model: tags of retained steps per task
    episodes: list[list[list[int]]] = [[] for _ in range(n_tasks)]  # model: tags of each episode per task
    counters: dict[int, int] = {}
    total = 0
    for kind, arg in ops:
        if kind == "add":
            ids, lens = [t for t, _ in arg], [ln for _, ln in arg]
            before = {t: counters.get(t, 0) for t in range(n_tasks)}
            buf.add(np.array(ids), make_episodes(ids, lens, counters, horizon=9))
            for t, ln in arg:
                ep = [t * TAG + before[t] + i for i in range(ln)]
                before[t] += ln
                steps[t].extend(ep)
                if ln:
                    episodes[t].append(ep)
                total += ln
        else:
            buf.clear(np.array(arg))
            for t in arg:
                steps[t].clear()
                episodes[t].clear()
                counters[t] = 0
        assert buf.allocated_slots <= capacity
    assert buf.total_steps_added == total
    np.testing.assert_array_equal(buf.sizes, [len(s) for s in steps])
    rng = np.random.default_rng(0)
    for t in range(n_tasks):
        retained = set(steps[t])
        whole = [ep for ep in episodes[t] if set(ep) <= retained]
        assert buf.n_episodes(t) == len(whole)
        if not steps[t]:
            continue
        # Stored multiset, read straight from the slots (all of 0..size-1 are in use).
        stored = buf.gather_field("obs", np.array([t]), np.arange(len(steps[t]))[None, :])[0, :, 0]
        assert Counter(stored.astype(np.int64).tolist()) == Counter(steps[t])
        assert set(tags(buf.sample(np.array([t]), 64, rng)).ravel().tolist()) <= retained
        if whole:
            batch, mask = buf.sample_episodes(np.full(8, t), rng)
            for i in range(8):
                assert tags(batch)[i][mask[i]].tolist() in whole


# ---------------------------------------------------------------------------------------------- the pooled layout


def _random_ops(buf: TaskReplay, twin: TaskReplay, seed: int, n_ops: int = 40) -> None:
    """The same random adds (episodes long enough to wrap the rings) and clears on two buffers."""
    rng = np.random.default_rng(seed)
    counters: dict[int, int] = {}
    for _ in range(n_ops):
        if rng.random() < 0.15:
            ids = rng.integers(0, buf.n_tasks, size=rng.integers(1, 3))
            buf.clear(ids)
            twin.clear(ids)
            for t in ids.tolist():
                counters[t] = 0
            continue
        ids = rng.integers(0, buf.n_tasks, size=rng.integers(1, 4)).tolist()
        lens = rng.integers(0, 9, size=len(ids)).tolist()
        ep = make_episodes(ids, lens, dict(counters), horizon=9)
        buf.add(np.array(ids), ep)
        twin.add(np.array(ids), make_episodes(ids, lens, counters, horizon=9))


def _same_draws(a: TaskReplay, b: TaskReplay, seed: int) -> None:
    np.testing.assert_array_equal(a.sizes, b.sizes)
    np.testing.assert_array_equal(a.episode_counts, b.episode_counts)
    assert a.total_steps_added == b.total_steps_added
    have = np.flatnonzero(a.sizes > 0)
    whole = np.flatnonzero(a.episode_counts > 0)
    if have.size:
        ids = np.repeat(have, 2)
        for kind in ("dense", "sparse"):
            x, y = (
                a.sample(ids, 32, np.random.default_rng(seed), kind),
                b.sample(ids, 32, np.random.default_rng(seed), kind),
            )
            for f in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh"):
                np.testing.assert_array_equal(getattr(x, f), getattr(y, f), err_msg=f)
        slots = a.sample_indices(ids, 16, np.random.default_rng(seed))
        for f in ("ep_id", "ep_start", "ep_len", "success"):
            np.testing.assert_array_equal(a.gather_field(f, ids, slots), b.gather_field(f, ids, slots), err_msg=f)
    if whole.size:
        ea, ma = a.sample_episodes(np.repeat(whole, 3), np.random.default_rng(seed), max_len=12)
        eb, mb = b.sample_episodes(np.repeat(whole, 3), np.random.default_rng(seed), max_len=12)
        np.testing.assert_array_equal(ma, mb)
        np.testing.assert_array_equal(ea.obs, eb.obs)
        np.testing.assert_array_equal(ea.reward, eb.reward)


@pytest.mark.parametrize("seed", range(6))
def test_pooled_replay_draws_as_the_dense_one(seed: int) -> None:
    """Under the same adds (rings wrapping, several episodes of a task in one call) and clears, the pooled buffer
    returns exactly the dense buffer's transitions, fields and episodes for the same generator state; after a
    checkpoint round trip both the restored buffer and its further adds still agree."""
    cap, initial = int(np.random.default_rng(seed).integers(3, 20)), int(np.random.default_rng(seed + 9).integers(1, 6))
    dense = TaskReplay(5, cap, OBS_DIM, ACT_DIM, initial_capacity=initial)
    pooled = PooledTaskReplay(5, cap, OBS_DIM, ACT_DIM, initial_capacity=initial)
    _random_ops(dense, pooled, seed)
    _same_draws(dense, pooled, seed)
    restored = PooledTaskReplay(5, cap, OBS_DIM, ACT_DIM)
    restored.load_state_dict(pooled.state_dict())
    _same_draws(dense, restored, seed + 1)
    _random_ops(dense, restored, seed + 100, n_ops=10)
    _same_draws(dense, restored, seed + 2)


def test_pooled_memory_follows_the_written_rows() -> None:
    """One task of 1024 filled to its capacity of 20,000 (and past it: the ring reuses its rows), five others with
    10 steps: the pool holds those 20,050 rows (allocated to the next power of two), where the dense layout holds
    20,000 slots for every task."""
    n, cap = 1024, 20_000
    pooled = PooledTaskReplay(n, cap, OBS_DIM, ACT_DIM, initial_capacity=256)
    dense = TaskReplay(n, cap, OBS_DIM, ACT_DIM, initial_capacity=256)
    counters: dict[int, int] = {}
    for buf in (pooled, dense):
        counters.clear()
        for _ in range(25):
            buf.add(np.array([0]), make_episodes([0], [1000], counters, horizon=1000))
        buf.add(np.arange(1, 6), make_episodes(list(range(1, 6)), [10] * 5, counters, horizon=10))
    assert pooled.pooled_rows == cap + 50 and pooled.allocated_slots == dense.allocated_slots == cap
    per_row = sum(v.itemsize * int(np.prod(v.shape[1:])) for v in pooled._arrays().values())
    assert next(iter(pooled._data.values())).shape[0] == 32_768
    assert pooled.nbytes == 32_768 * per_row + n * cap * 8 + pooled._log.nbytes  # pool + the slot map + the log
    assert dense.nbytes == n * cap * per_row + dense._log.nbytes
    np.testing.assert_array_equal(pooled.sizes[:7], [cap, 10, 10, 10, 10, 10, 0])


def test_pooled_replay_refuses_unwritten_slots_and_foreign_states() -> None:
    pooled = PooledTaskReplay(3, 8, OBS_DIM, ACT_DIM, initial_capacity=8)
    pooled.add(np.array([0]), make_episodes([0], [3], {}))
    assert pooled.gather_field("obs", np.array([0]), np.array([[0, 2]])).shape == (1, 2, OBS_DIM)
    with pytest.raises(ValueError, match="never written"):
        pooled.gather_field("obs", np.array([0]), np.array([[3]]))
    with pytest.raises(ValueError, match="never written"):
        pooled.gather(np.array([1]), np.array([[0]]))
    dense = TaskReplay(3, 8, OBS_DIM, ACT_DIM)
    dense.add(np.array([0]), make_episodes([0], [3], {}))
    with pytest.raises(ValueError, match="loads its own kind"):
        pooled.load_state_dict(dense.state_dict())
    state = pooled.state_dict()
    state["slot_row"] = np.where(state["slot_row"] == 2, 1, state["slot_row"])  # two slots on one row
    with pytest.raises(ValueError, match="one to one"):
        PooledTaskReplay(3, 8, OBS_DIM, ACT_DIM).load_state_dict(state)
    with pytest.raises(ValueError, match="capacity"):
        PooledTaskReplay(3, 9, OBS_DIM, ACT_DIM).load_state_dict(pooled.state_dict())
