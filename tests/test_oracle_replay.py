"""Oracle tests of replay sampling: uniformity (chi-square, fixed seeds), per-task isolation with tasks of unequal
sizes, and episode bounds after the ring wraps. Steps are tagged as in ``tests/test_replay.py``."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from metarelabel.data import TaskReplay
from tests.test_replay import ACT_DIM, OBS_DIM, TAG, dense_of, make_episodes, tags


def chi2_critical(df: int, z: float = 3.09) -> float:
    """Upper 0.1% point of the chi-square distribution (Wilson-Hilferty approximation)."""
    return df * (1 - 2 / (9 * df) + z * np.sqrt(2 / (9 * df))) ** 3


def chi2(counts: np.ndarray) -> float:
    expected = counts.sum() / counts.size
    return float(((counts - expected) ** 2 / expected).sum())


def unequal_buffer() -> TaskReplay:
    """Task 0: 30 steps (not wrapped), task 1: 7 steps, task 2: 55 steps written into capacity 40 (wrapped)."""
    buf = TaskReplay(3, 40, OBS_DIM, ACT_DIM, initial_capacity=4)
    counters: dict[int, int] = {}
    buf.add(np.array([0, 1, 2, 0, 2]), make_episodes([0, 1, 2, 0, 2], [20, 7, 25, 10, 30], counters))
    return buf


def test_transitions_are_drawn_uniformly_and_only_from_their_own_task():
    buf = unequal_buffer()
    assert buf.sizes.tolist() == [30, 7, 40]
    rng = np.random.default_rng(0)
    ids = np.array([0, 1, 2, 1])
    t = tags(buf.sample(ids, 6000, rng))
    retained = {0: range(0, 30), 1: range(0, 7), 2: range(15, 55)}  # task 2 keeps its most recent 40 steps
    for row, task in enumerate(ids.tolist()):
        assert (t[row] // TAG == task).all(), "a task's batch holds only its own transitions"
        steps = t[row] - task * TAG
        lo, hi = retained[task].start, retained[task].stop
        assert steps.min() >= lo and steps.max() < hi
        counts = np.bincount(steps - lo, minlength=hi - lo)
        assert (counts > 0).all(), "every retained transition can be drawn"
        assert chi2(counts) < chi2_critical(hi - lo - 1), (task, chi2(counts))


def test_context_sampling_is_uniform_with_replacement_too():
    buf = unequal_buffer()
    t = tags(buf.sample_context(np.array([1]), 7000, np.random.default_rng(1), "sparse"))
    counts = np.bincount(t[0] - TAG, minlength=7)
    assert counts.size == 7 and chi2(counts) < chi2_critical(6)


def test_whole_episodes_are_picked_uniformly_and_read_within_their_bounds():
    buf = TaskReplay(2, 24, OBS_DIM, ACT_DIM, initial_capacity=4)
    counters: dict[int, int] = {}
    # task 0: episodes [0,5) [5,10) [10,16) [16,20) [20,26) [26,30); the ring keeps [6, 30): [5,10) is cut
    lens0 = [5, 5, 6, 4, 6, 4]
    buf.add(np.zeros(6, np.int64), make_episodes([0] * 6, lens0, counters))
    buf.add(np.array([1, 1]), make_episodes([1, 1], [3, 2], counters))
    assert buf.n_episodes(0) == 4 and buf.n_episodes(1) == 2
    rng = np.random.default_rng(2)
    start, length = buf.episode_index(np.zeros(4000, np.int64), rng)
    whole = {10: 6, 16: 4, 20: 6, 26: 4}
    assert set(start.tolist()) == set(whole)
    assert all(whole[s] == n for s, n in zip(start.tolist(), length.tolist(), strict=True))
    counts = np.array([np.sum(start == s) for s in whole])
    assert chi2(counts) < chi2_critical(3), counts
    batch, mask = buf.sample_episodes(np.array([0, 1] * 50), rng)
    t = tags(batch)
    for i in range(100):
        n = int(mask[i].sum())
        task = i % 2
        first = int(t[i, 0] - task * TAG)
        np.testing.assert_array_equal(t[i, :n], task * TAG + first + np.arange(n))
        assert {0: whole, 1: {0: 3, 3: 2}}[task][first] == n


def test_errors_name_what_is_wrong():
    buf = unequal_buffer()
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"^batch_size must be a positive integer, got 0$"):
        buf.sample(np.array([0]), 0, rng)
    empty = TaskReplay(2, 10, OBS_DIM, ACT_DIM)
    with pytest.raises(ValueError, match=r"^cannot sample from task\(s\) \[1\]: no transitions stored$"):
        empty.sample_indices(np.array([1]), 3, rng)
    with pytest.raises(ValueError, match=r"^unknown field 'nope'; known fields: \['action', "):
        buf.gather_field("nope", np.array([0]), np.array([[0]]))
    with pytest.raises(ValueError, match=r"^task_id 3 out of range \[0, 3\)$"):
        buf.size(3)
    with pytest.raises(ValueError, match=r"^task_id must be an integer, got True$"):
        buf.size(True)
    assert buf.size(2) == 40


def test_context_sampling_defaults_to_the_dense_reward():
    buf = unequal_buffer()
    batch = buf.sample_context(np.array([0]), 50, np.random.default_rng(0))
    np.testing.assert_array_equal(batch.reward, dense_of(tags(batch)))


def test_load_state_dict_checks_and_copies():
    buf = unequal_buffer()
    state = buf.state_dict()
    other = TaskReplay(3, 40, OBS_DIM, ACT_DIM)
    wide = {k: (v.astype(np.float64) if isinstance(v, np.ndarray) else v) for k, v in state.items()}
    other.load_state_dict(wide)  # values given in another dtype are stored in the buffer's own
    for k, v in other.state_dict().items():
        if isinstance(v, np.ndarray):
            assert v.dtype == state[k].dtype, k
            np.testing.assert_array_equal(v, state[k])
    for k in ("obs", "count", "log"):
        wide[k] += 1  # the buffer holds copies
    np.testing.assert_array_equal(other.state_dict()["obs"], state["obs"])
    np.testing.assert_array_equal(other.state_dict()["count"], state["count"])
    np.testing.assert_array_equal(other.state_dict()["log"], state["log"])

    with pytest.raises(ValueError, match=r"^state_dict capacity=40 does not match this buffer's 50$"):
        TaskReplay(3, 50, OBS_DIM, ACT_DIM).load_state_dict(state)
    with pytest.raises(ValueError, match=r"^state_dict is missing \['log'\]$"):
        other.load_state_dict({k: v for k, v in state.items() if k != "log"})
    bad = dict(state, obs=state["obs"][:, :0])
    with pytest.raises(ValueError, match=r"^state_dict slot axes \(0, \d+\) must lie in \[1, 40\]$"):
        other.load_state_dict(bad)
    bad = dict(state, log=state["log"][:, :0])
    with pytest.raises(ValueError, match=r"^state_dict slot axes \(\d+, 0\) must lie in \[1, 40\]$"):
        other.load_state_dict(bad)
    alloc = state["obs"].shape[1]
    bad = dict(state, obs=state["obs"][:, :, :2])
    with pytest.raises(
        ValueError, match=rf"^state_dict\['obs'\] has shape \(3, {alloc}, 2\), expected \(3, {alloc}, 3\)$"
    ):
        other.load_state_dict(bad)
    bad = dict(state, count=state["count"][:2])
    with pytest.raises(ValueError, match=r"^state_dict count/ep_head/ep_first must have shape \[n_tasks\]$"):
        other.load_state_dict(bad)
    log_alloc = state["log"].shape[1]
    bad = dict(state, log=state["log"][:2])
    with pytest.raises(
        ValueError, match=rf"^state_dict\['log'\] has shape \(2, {log_alloc}\), expected \(3, {log_alloc}\)$"
    ):
        other.load_state_dict(bad)
    tiny = TaskReplay(1, 1, OBS_DIM, ACT_DIM, initial_capacity=1)  # slot axes of length 1 are valid
    tiny.add(np.array([0]), make_episodes([0], [1], {}))
    TaskReplay(1, 1, OBS_DIM, ACT_DIM, initial_capacity=1).load_state_dict(tiny.state_dict())


def test_episode_log_grows_past_its_initial_size_and_wraps_with_the_ring():
    buf = TaskReplay(2, 300, OBS_DIM, ACT_DIM, initial_capacity=4)
    counters: dict[int, int] = {}
    for _ in range(10):  # 100 two-step episodes for task 0: more than the log's initial 64 entries
        buf.add(np.zeros(10, np.int64), make_episodes([0] * 10, [2] * 10, counters))
    buf.add(np.array([1]), make_episodes([1], [3], counters))
    assert buf.n_episodes(0) == 100 and buf.n_episodes(1) == 1
    rng = np.random.default_rng(0)
    start, length = buf.episode_index(np.zeros(20000, np.int64), rng)
    assert set(start.tolist()) == set(range(0, 200, 2)) and (length == 2).all()
    counts = np.bincount(start // 2, minlength=100)
    assert chi2(counts) < chi2_critical(99)
    for _ in range(6):  # 60 more: 320 steps into 300 slots, the first 10 episodes are overwritten
        buf.add(np.zeros(10, np.int64), make_episodes([0] * 10, [2] * 10, counters))
    assert buf.n_episodes(0) == 150
    start, length = buf.episode_index(np.zeros(30000, np.int64), rng)
    assert set(start.tolist()) == set(range(20, 320, 2)) and (length == 2).all()
    assert chi2(np.bincount(start // 2 - 10, minlength=150)) < chi2_critical(149)
    batch, mask = buf.sample_episodes(np.zeros(50, np.int64), rng)
    t = tags(batch)
    assert mask.all() and (t[:, 1] == t[:, 0] + 1).all() and (t[:, 0] % 2 == 0).all() and t.min() >= 20
    assert buf.episode_index(np.array([1]), rng)[0].tolist() == [0]  # the other task's log is untouched


def test_slot_axis_grows_by_doubling_to_exactly_what_is_needed():
    buf = TaskReplay(1, 100, OBS_DIM, ACT_DIM, initial_capacity=4)
    counters: dict[int, int] = {}
    buf.add(np.array([0]), make_episodes([0], [4], counters))
    assert buf.allocated_slots == 4
    buf.add(np.array([0]), make_episodes([0], [4], counters))
    assert buf.allocated_slots == 8
    buf.add(np.array([0]), make_episodes([0], [1], counters))
    assert buf.allocated_slots == 16
    with pytest.raises(ValueError, match=r"^slots must lie in \[0, 16\), got \[0, 16\]$"):
        buf.gather(np.array([0]), np.array([[0, 16]]))
    with pytest.raises(ValueError, match=r"^slots must lie in \[0, 16\), got \[-1, 3\]$"):
        buf.gather(np.array([0]), np.array([[-1, 3]]))


def test_one_step_episodes_and_row_order_of_many_episodes_in_one_add():
    buf = TaskReplay(3, 1000, OBS_DIM, ACT_DIM, initial_capacity=4)
    counters: dict[int, int] = {}
    ids = np.array([2, 0, 1] * 20)  # 60 one-step episodes, interleaved tasks: stored in row order per task
    buf.add(ids, make_episodes(ids.tolist(), [1] * 60, counters))
    assert buf.sizes.tolist() == [20, 20, 20] and buf.episode_counts.tolist() == [20, 20, 20]
    for task in range(3):
        got = tags(buf.gather(np.array([task]), np.arange(20)[None, :]))[0]
        np.testing.assert_array_equal(got, task * TAG + np.arange(20))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"n_tasks": 0}, "n_tasks must be a positive integer, got 0"),
        ({"capacity": 0}, "capacity must be a positive integer, got 0"),
        ({"obs_dim": 0}, "obs_dim must be a positive integer, got 0"),
        ({"action_dim": 0}, "action_dim must be a positive integer, got 0"),
        ({"initial_capacity": 0}, "initial_capacity must be a positive integer, got 0"),
        ({"reward_kinds": ()}, "reward_kinds must name at least one reward kind"),
        ({"reward_kinds": ("dense", "")}, "reward_kinds must be non-empty strings, got ('dense', '')"),
        ({"reward_kinds": ("dense", 3)}, "reward_kinds must be non-empty strings, got ('dense', 3)"),
        ({"reward_kinds": ("a", "a")}, "reward_kinds must be unique, got ('a', 'a')"),
    ],
)
def test_constructor_errors_name_the_argument(kwargs, message):
    args = {"n_tasks": 2, "capacity": 10, "obs_dim": OBS_DIM, "action_dim": ACT_DIM, **kwargs}
    with pytest.raises(ValueError) as err:
        TaskReplay(**args)
    assert str(err.value) == message


def test_storage_dtypes_are_compact():
    buf = unequal_buffer()
    state = buf.state_dict()
    assert state["obs"].dtype == np.float32 and state["terminated"].dtype == np.bool_
    assert (
        state["ep_start"].dtype == np.int64 and state["ep_len"].dtype == np.int32 and state["ep_id"].dtype == np.int64
    )
    assert state["ep_first"].dtype == np.int64
    assert buf.episode_index(np.array([0]), np.random.default_rng(0))[1].dtype == np.int64


def test_episode_log_grows_by_doubling_to_what_the_whole_episodes_need():
    """The log holds the whole episodes' starts: it doubles from 64 to the smallest size that holds them (128 for
    exactly 128), and does not grow while the ring keeps fewer whole episodes than it holds."""
    buf = TaskReplay(1, 10_000, OBS_DIM, ACT_DIM, initial_capacity=4)
    counters: dict[int, int] = {}
    buf.add(np.zeros(128, np.int64), make_episodes([0] * 128, [1] * 128, counters))
    assert buf.n_episodes(0) == 128 and buf.state_dict()["log"].shape == (1, 128)
    start, _ = buf.episode_index(np.zeros(3000, np.int64), np.random.default_rng(0))
    assert set(start.tolist()) == set(range(128))
    # capacity 100, 10-step episodes: at most 10 whole episodes at a time, however many were written
    ring = TaskReplay(1, 100, OBS_DIM, ACT_DIM, initial_capacity=4)
    counters = {}
    for _ in range(50):
        ring.add(np.array([0]), make_episodes([0], [10], counters))
    assert ring.n_episodes(0) == 10 and ring.state_dict()["log"].shape == (1, 64)
    start, _ = ring.episode_index(np.zeros(2000, np.int64), np.random.default_rng(1))
    assert set(start.tolist()) == set(range(400, 500, 10))


def test_sampling_errors_and_empty_requests():
    buf = unequal_buffer()
    rng = np.random.default_rng(0)
    assert len(buf) == 30 + 7 + 40
    none = TaskReplay(2, 10, OBS_DIM, ACT_DIM)
    assert none.episode_counts.dtype == np.int64 and none.episode_counts.tolist() == [0, 0]
    with pytest.raises(ValueError, match=r"^cannot sample from task\(s\) \[1\]: no whole episodes stored$"):
        none.episode_index(np.array([1]), rng)
    with pytest.raises(ValueError, match=r"^max_len must be a positive integer, got 0$"):
        buf.sample_episodes(np.array([0]), rng, max_len=0)
    with pytest.raises(ValueError, match=r"^task_ids must be 1-D, got shape \(1, 2\)$"):
        buf.sample(np.array([[0, 1]]), 3, rng)
    with pytest.raises(ValueError, match=r"^task_ids must be integers, got dtype float64$"):
        buf.sample(np.array([0.0, 1.0]), 3, rng)
    # no task requested: empty batches of the right trailing shapes
    assert buf.sample([], 4, rng).obs.shape == (0, 4, OBS_DIM)
    batch, mask = buf.sample_episodes(np.array([], np.int64), rng)
    assert mask.shape == (0, 0) and batch.obs.shape == (0, 0, OBS_DIM)


def test_add_errors_name_the_bad_field_and_its_shapes():
    buf = TaskReplay(2, 10, OBS_DIM, ACT_DIM)
    ep = make_episodes([0], [3], {}, horizon=4)
    ids = np.array([0])
    cases = [
        ({"obs": ep.obs[:, :, 0]}, rf"^episodes.obs must be \[n=1, L, {OBS_DIM}\], got \(1, 4\)$"),
        ({"obs": np.concatenate([ep.obs, ep.obs])}, rf"^episodes.obs must be \[n=1, L, {OBS_DIM}\], got \(2, 4, 3\)$"),
        ({"obs": ep.obs[:, :, :2]}, r"^episodes.obs must be \[n=1, L, 3\], got \(1, 4, 2\)$"),
        ({"action": ep.obs}, r"^episodes.action must have shape \(1, 4, 2\), got \(1, 4, 3\)$"),
        ({"rewards": {**ep.rewards, "dense": ep.rewards["dense"][:, :3]}},
         r"^episodes.rewards\['dense'\] must have shape \(1, 4\), got \(1, 3\)$"),
        ({"valid": np.array([[True, False, True, False]])},
         r"^episodes.valid must be a prefix mask \(valid steps first, then padding\)$"),
    ]  # fmt: skip
    for change, message in cases:
        with pytest.raises(ValueError, match=message):
            buf.add(ids, replace(ep, **change))
    assert len(buf) == 0


def test_load_state_dict_keeps_copies_of_arrays_already_in_the_storage_dtype():
    buf = unequal_buffer()
    state = buf.state_dict()
    other = TaskReplay(3, 40, OBS_DIM, ACT_DIM)
    other.load_state_dict(state)
    for k in ("obs", "count", "ep_head", "ep_first", "log"):
        state[k] += 1  # same dtype as the storage: no conversion copies them
    for k, v in other.state_dict().items():
        np.testing.assert_array_equal(v, buf.state_dict()[k], err_msg=k)
