"""Oracle tests of relabelled rewards and hindsight tasks on transitions where ``obs`` and ``next_obs`` give
different rewards (the point robot rewards the *new* state), with expectations computed by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from metarelabel.data.replay import TaskReplay
from metarelabel.data.types import Episodes, Transitions
from metarelabel.envs.point_robot import PointRobot
from metarelabel.envs.rand_params import PointRobotParams
from metarelabel.relabel import ECConfig, EpisodeClustering, SERConfig, SingleEpisodeRelabeling, StrategyContext
from metarelabel.relabel.base import relabel_rewards, replace_slots

FAM = PointRobot(goal_radius=1.0, success_radius=0.2)
TRAIN = np.array([[1.0, 0.0], [0.0, 1.0]])


def sparse(pos: np.ndarray, goal: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(pos - goal, axis=-1)
    return np.where(d <= 0.2, 1.0 - d, 0.0)


def ctx_of(rl: TaskReplay, seed: int = 0, batch: int = 12, context: int = 6) -> StrategyContext:
    return StrategyContext(
        family=FAM,
        train_tasks=TRAIN,
        rl=rl,
        encoder=rl,
        batch_size=batch,
        context_size=context,
        rl_reward="sparse",
        context_reward="dense",
        reward_fn=FAM.reward,
        device=torch.device("cpu"),
        rng=np.random.default_rng(seed),
        torch_rng=torch.Generator().manual_seed(seed),
    )


def episodes(paths: list[np.ndarray], horizon: int) -> Episodes:
    """Episodes through the given positions (path i has len(paths[i]) - 1 valid steps); padding is junk that sits
    exactly on the goals, so any use of it shows up as a reward."""
    n = len(paths)
    obs = np.tile(TRAIN[0].astype(np.float32), (n, horizon, 1))
    nxt = obs.copy()
    valid = np.zeros((n, horizon), bool)
    for i, p in enumerate(paths):
        k = len(p) - 1
        obs[i, :k], nxt[i, :k], valid[i, :k] = p[:-1], p[1:], True
    act = np.clip((nxt - obs) / FAM.max_action, -1, 1).astype(np.float32)
    return episodes_under(FAM, TRAIN[np.arange(n) % 2][:, None, :], obs, act, nxt, valid)


def episodes_under(fam, tasks, obs, act, nxt, valid) -> Episodes:
    """Episodes of these transitions, with every reward kind and the success computed by ``fam`` under ``tasks``
    (``[n, 1, task_dim]``), never terminated or truncated."""
    z = np.zeros(valid.shape, bool)
    return Episodes(
        obs=obs,
        action=act,
        pre_tanh=act.copy(),
        rewards={k: fam.reward(tasks, obs, act, nxt, k) * valid for k in fam.reward_kinds},
        next_obs=nxt,
        terminated=z,
        truncated=z.copy(),
        log_prob=np.zeros(valid.shape, np.float32),
        success=fam.success(tasks, obs, act, nxt) & valid,
        valid=valid,
    )


def test_relabelled_rewards_are_computed_on_next_obs():
    # row 0 starts on the goal and leaves it (reward 0); row 1 arrives 0.1 from it (reward 0.9)
    goal = np.array([[0.5, 0.5]])
    obs = np.array([[[0.5, 0.5], [0.5, 0.9]]], np.float32)
    nxt = np.array([[[0.5, 0.9], [0.5, 0.6]]], np.float32)
    z = np.zeros((1, 2), np.float32)
    batch = Transitions(obs, np.zeros((1, 2, 2), np.float32), z, nxt, z, z, z, np.zeros((1, 2, 2), np.float32))
    out = relabel_rewards(ctx_of(TaskReplay(1, 10, 2, 2, FAM.reward_kinds)), batch, goal, "sparse")
    np.testing.assert_allclose(out.reward, [[0.0, 0.9]], atol=1e-6)
    dense = relabel_rewards(ctx_of(TaskReplay(1, 10, 2, 2, FAM.reward_kinds)), batch, goal, "dense")
    np.testing.assert_allclose(dense.reward, [[-0.4, -0.1]], atol=1e-6)
    assert out.reward.dtype == np.float32


def test_replace_slots_swaps_exactly_the_masked_slots_and_fills_optional_fields():
    def tr(v: float, t: int) -> Transitions:
        a = np.full((t, 2), v, np.float32)
        return Transitions(a[..., None], a[..., None], a, a[..., None], a, a, a, a[..., None])

    base = tr(0.0, 3)
    two = tr(1.0, 2)
    two.reward[1] = 2.0  # rows are placed in order: the first masked slot gets the first row
    rows = Transitions(**{**two.__dict__, "weight": np.full((2, 2), 5.0, np.float32)})
    out = replace_slots(base, np.array([True, False, True]), rows)
    np.testing.assert_array_equal(out.reward, [[1, 1], [0, 0], [2, 2]])
    np.testing.assert_array_equal(out.weight, [[5, 5], [1, 1], [5, 5]])  # "not given" weight is 1
    assert out.bootstrap is None
    np.testing.assert_array_equal(base.reward, 0.0)  # the input is not modified


def test_ser_hindsight_task_is_the_final_next_obs_and_every_reward_is_recomputed():
    rl = TaskReplay(2, 100, 2, 2, FAM.reward_kinds)
    # task 0: 0 -> (0.3, 0) -> (0.6, 0) -> (0.6, 0.4); task 1: 0 -> (0, -0.5) -> (-0.2, -0.5)
    p0 = np.array([[0, 0], [0.3, 0], [0.6, 0], [0.6, 0.4]], np.float32)
    p1 = np.array([[0, 0], [0, -0.5], [-0.2, -0.5]], np.float32)
    rl.add(np.array([0, 1]), episodes([p0, p1], horizon=4))
    r = SingleEpisodeRelabeling(SERConfig(k=1.0), ctx_of(rl, seed=3))
    batch, _ = r.sample(np.array([0, 1, 0]), np.random.default_rng(4), 0)
    np.testing.assert_allclose(batch.tasks, [[0.6, 0.4], [-0.2, -0.5], [0.6, 0.4]], atol=1e-6)
    for i, path in enumerate([p0, p1, p0]):
        goal = batch.tasks[i]
        # every transition is one of the slot's episode's valid steps
        steps = {tuple(np.round(x, 4)) for x in path[1:]}
        assert {tuple(np.round(x, 4)) for x in batch.rl.next_obs[i]} <= steps
        assert {tuple(np.round(x, 4)) for x in batch.context.next_obs[i]} <= steps
        np.testing.assert_allclose(batch.rl.reward[i], sparse(batch.rl.next_obs[i], goal), atol=1e-6)
        np.testing.assert_allclose(
            batch.context.reward[i], -np.linalg.norm(batch.context.next_obs[i] - goal, axis=-1), atol=1e-6
        )
        # the step into the hindsight goal (reward 1) and the one before it (0.4 / 0.2 away: reward 0) differ
        # although that step's obs is the same point: reward is a function of next_obs
    assert np.isclose(batch.rl.reward, 1.0).any()


def test_ser_on_a_goal_and_dynamics_family_moves_the_goal_and_keeps_each_slots_dynamics():
    """point-robot-params: task [g_x, g_y, u_m, u_d]. The hindsight task is the final position with the slot's own
    exponents (the episode was collected under them); rewards are recomputed under that goal by hand."""
    fam = PointRobotParams(success_radius=0.2)
    train = np.array([[1.0, 0.0, 0.7, -0.3], [0.0, 1.0, -0.9, 0.4]])
    rl = TaskReplay(2, 100, 4, 2, fam.reward_kinds)
    # positions, velocities arbitrary (the reward reads p' only): task 0 ends at (0.5, 0.25), task 1 at (-0.1, 0.3)
    paths = [
        np.array([[0, 0, 0, 0], [0.2, 0.1, 0.2, 0.1], [0.5, 0.25, 0.3, 0.15]], np.float32),
        np.array([[0, 0, 0, 0], [0.1, 0.1, 0.1, 0.1], [0.0, 0.35, -0.1, 0.25], [-0.1, 0.3, -0.1, -0.05]], np.float32),
    ]
    horizon = 3
    obs = np.zeros((2, horizon, 4), np.float32)
    nxt = np.zeros_like(obs)
    valid = np.zeros((2, horizon), bool)
    for i, q in enumerate(paths):
        k = len(q) - 1
        obs[i, :k], nxt[i, :k], valid[i, :k] = q[:-1], q[1:], True
    act = np.zeros((2, horizon, 2), np.float32)
    rl.add(np.array([0, 1]), episodes_under(fam, train[:, None, :], obs, act, nxt, valid))
    ctx = StrategyContext(
        **{
            **ctx_of(rl, seed=2, batch=30, context=10).__dict__,
            "family": fam,
            "train_tasks": train,
            "reward_fn": fam.reward,
        }
    )
    batch, info = SingleEpisodeRelabeling(SERConfig(k=1.0), ctx).sample(
        np.array([1, 0, 0]), np.random.default_rng(5), 0
    )
    want = np.array([[-0.1, 0.3, -0.9, 0.4], [0.5, 0.25, 0.7, -0.3], [0.5, 0.25, 0.7, -0.3]])
    np.testing.assert_allclose(batch.tasks, want, atol=1e-6)
    assert batch.relabeled.all()
    for i in range(3):
        pos = batch.rl.next_obs[i, :, :2].astype(np.float64)
        np.testing.assert_allclose(batch.rl.reward[i], sparse(pos, want[i, :2]), atol=1e-6)
        cpos = batch.context.next_obs[i, :, :2].astype(np.float64)
        np.testing.assert_allclose(batch.context.reward[i], -np.linalg.norm(cpos - want[i, :2], axis=-1), atol=1e-6)
    assert np.isclose(batch.rl.reward, 1.0).any()  # the step into the hindsight goal pays in full
    # HTR's Fig. 10 distance is the goal's, not the norm of goal and dynamics exponents together
    goal_norms = [np.hypot(-0.1, 0.3), np.hypot(0.5, 0.25), np.hypot(0.5, 0.25)]
    assert info["relabel/task_distance"] == pytest.approx(np.mean(goal_norms), abs=1e-6)


def test_ec_relabels_valid_steps_under_the_cell_centre_from_the_last_valid_transition():
    rl = TaskReplay(2, 100, 2, 2, FAM.reward_kinds)
    ctx = ctx_of(rl, seed=5, batch=40, context=10)
    ec = EpisodeClustering(ECConfig(k=1.0, ec_cell_size=0.5, ec_exploration_ratio=0.0), ctx)
    # two valid steps of a 4-step horizon, ending at (0.3, 0.2): cell (0, 0), centre (0.25, 0.25)
    p = np.array([[0, 0], [0.3, 0.6], [0.3, 0.2]], np.float32)
    eps = episodes([p], horizon=4)
    rl.add(np.array([0, 1]), episodes([p, p], horizon=4))  # the real buffers (PEARL's half of the batch)
    ec.observe(np.array([0]), eps)
    assert ec.cell_keys == {(0, 0): 0}
    np.testing.assert_allclose(ec.cell_tasks[0], [0.25, 0.25])
    assert ec.buffers.sizes[0] == 2, "only the valid steps are stored"
    centre = np.array([0.25, 0.25])
    stored = ec.buffers.gather(np.array([0]), np.array([[0, 1]]), "sparse")
    # step 1 starts near the centre (0.3, 0.6 is 0.35 away) and ends 0.07 from it: reward from next_obs only
    np.testing.assert_allclose(stored.reward[0], sparse(p[1:], centre), atol=1e-6)
    assert stored.reward[0, 0] == 0.0 and stored.reward[0, 1] > 0.9
    # success is stored under the cell's task too: only the step that ends 0.07 from the centre
    np.testing.assert_array_equal(ec.buffers.gather_field("success", np.array([0]), np.array([[0, 1]]))[0], [0, 1])
    batch, _ = ec.sample(np.array([1]), np.random.default_rng(0), 0)
    np.testing.assert_allclose(batch.tasks, [centre])
    np.testing.assert_allclose(batch.rl.reward[0], sparse(batch.rl.next_obs[0], centre), atol=1e-6)
    np.testing.assert_allclose(
        batch.context.reward[0], -np.linalg.norm(batch.context.next_obs[0] - centre, axis=-1), atol=1e-6
    )


def _transitions(next_obs: np.ndarray) -> Transitions:
    t, b = next_obs.shape[:2]
    z = np.zeros((t, b), np.float32)
    a = np.zeros((t, b, 2), np.float32)
    return Transitions(next_obs.astype(np.float32), a, z, next_obs.astype(np.float32), z, z, z, a)


def test_reward_diagnostics_by_hand():
    from metarelabel.relabel.base import reward_diagnostics

    ctx = ctx_of(TaskReplay(1, 10, 2, 2, FAM.reward_kinds))
    tasks = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    relabeled = np.array([True, False, True])
    nxt = np.array([[[0, 0], [0.5, 0]], [[1, 0], [1, 0.1]], [[5, 5], [0, 1]]])  # success: [1 0] [1 1] [0 1]
    info = reward_diagnostics(ctx, _transitions(nxt), relabeled, tasks)
    assert info == pytest.approx(
        {
            "relabel/fraction": 2 / 3,
            "relabel/success_hindsight": 2 / 6,
            "relabel/success_true": 2 / 6,
            "relabel/hindsight_success_share": 0.5,
            "relabel/task_distance": 0.5,  # mean norm of the relabelled tasks (0, 0) and (0, 1)
        }
    )
    one = reward_diagnostics(ctx, _transitions(nxt[:1]), relabeled[:1], tasks[:1])  # a single rewarded transition
    assert one["relabel/hindsight_success_share"] == 1.0
    none = reward_diagnostics(ctx, _transitions(nxt[:1] + 3.0), np.array([False]), tasks[:1])
    assert none["relabel/hindsight_success_share"] == 0.0 and np.isnan(none["relabel/task_distance"])


def test_standard_batches_use_the_rl_and_context_reward_kinds_and_buffers():
    from metarelabel.relabel.base import standard_batches

    rl = TaskReplay(2, 100, 2, 2, FAM.reward_kinds)
    enc = TaskReplay(2, 100, 2, 2, FAM.reward_kinds)
    p = np.array([[0, 0], [0.5, 0], [1.0, 0]], np.float32)
    rl.add(np.array([0, 1]), episodes([p, p], horizon=2))
    enc.add(np.array([0, 1]), episodes([p[:2], p[:2]], horizon=2))  # the encoder buffer holds only the first step
    ctx = StrategyContext(**{**ctx_of(rl).__dict__, "encoder": enc})
    r, c = standard_batches(ctx, np.array([1, 0]), np.random.default_rng(0))
    np.testing.assert_allclose(r.reward, sparse(r.next_obs, TRAIN[[1, 0]][:, None, :]), atol=1e-6)  # rl: sparse
    np.testing.assert_allclose(c.next_obs[..., 0], 0.5)
    np.testing.assert_allclose(c.reward, -np.linalg.norm(c.next_obs - TRAIN[[1, 0]][:, None, :], axis=-1), atol=1e-6)
    swapped = StrategyContext(**{**ctx.__dict__, "rl_reward": "dense", "context_reward": "sparse"})
    r, c = standard_batches(swapped, np.array([1, 0]), np.random.default_rng(0))
    np.testing.assert_allclose(r.reward, -np.linalg.norm(r.next_obs - TRAIN[[1, 0]][:, None, :], axis=-1), atol=1e-6)
    np.testing.assert_allclose(c.reward, sparse(c.next_obs, TRAIN[[1, 0]][:, None, :]), atol=1e-6)


def test_relabelled_rewards_are_float32_whatever_the_reward_function_returns():
    ctx = ctx_of(TaskReplay(1, 10, 2, 2, FAM.reward_kinds))
    ctx = StrategyContext(**{**ctx.__dict__, "reward_fn": lambda t, o, a, n, k: np.ones(o.shape[:2], np.float64)})
    out = relabel_rewards(ctx, _transitions(np.zeros((1, 3, 2))), np.zeros((1, 2)), "sparse")
    assert out.reward.dtype == np.float32


def test_replace_slots_optional_fields_given_on_either_side():
    base = _transitions(np.zeros((2, 2, 2)))
    rows = _transitions(np.ones((1, 2, 2)))
    boot = Transitions(**{**rows.__dict__, "bootstrap": np.full((1, 2), 7.0, np.float32)})
    out = replace_slots(base, np.array([False, True]), boot)  # no weight on either side, bootstrap on one
    assert out.weight is None
    np.testing.assert_array_equal(out.bootstrap[1], 7.0)
    assert np.isnan(out.bootstrap[0]).all() and out.bootstrap.dtype == np.float32
    weighted = Transitions(**{**base.__dict__, "weight": np.full((2, 2), 3.0, np.float32)})
    out = replace_slots(weighted, np.array([True, False]), rows)  # weight on the batch side only
    np.testing.assert_array_equal(out.weight, [[1, 1], [3, 3]])
    assert out.weight.dtype == np.float32


def test_relabeler_settings_are_checked_with_clear_messages():
    rl = TaskReplay(2, 10, 2, 2, FAM.reward_kinds)
    with pytest.raises(TypeError, match=r"^SingleEpisodeRelabeling takes a SERConfig, got ECConfig$"):
        SingleEpisodeRelabeling(ECConfig(), ctx_of(rl))
    from metarelabel.config import ConfigError

    with pytest.raises(ConfigError, match=r"^k_anneal_iterations: must be >= 0, got -1$"):
        SERConfig(k_anneal_iterations=-1).check()
    one = SERConfig(k=0.6, k_anneal_iterations=1)
    assert (one.k_at(0), one.k_at(1), one.k_at(5)) == (0.6, 0.0, 0.0)


class RecordingRobot(PointRobot):
    """The point robot, recording what its hindsight_task was given."""

    def __init__(self) -> None:
        super().__init__(goal_radius=1.0, success_radius=0.2)
        self.calls: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def hindsight_task(self, obs, action, next_obs):
        self.calls.append((np.array(obs), np.array(action), np.array(next_obs)))
        return super().hindsight_task(obs, action, next_obs)


def _ser_buffer() -> tuple[TaskReplay, np.ndarray]:
    rl = TaskReplay(2, 100, 2, 2, FAM.reward_kinds)
    p = np.array([[0, 0], [0.3, 0], [0.6, 0], [0.6, 0.4]], np.float32)
    rl.add(np.array([0, 1]), episodes([p, p[:3]], horizon=3))
    return rl, p


def test_ser_gives_the_family_the_whole_final_transition_and_draws_batches_across_the_episode():
    rl, p = _ser_buffer()
    fam = RecordingRobot()
    ctx = StrategyContext(**{**ctx_of(rl, seed=1).__dict__, "family": fam})
    batch, _ = SingleEpisodeRelabeling(SERConfig(k=1.0), ctx).sample(np.array([0, 1]), np.random.default_rng(0), 0)
    ((obs, act, nxt),) = fam.calls
    np.testing.assert_allclose(obs, [p[2], p[1]], atol=1e-6)  # the last valid transition of each episode
    np.testing.assert_allclose(nxt, [p[3], p[2]], atol=1e-6)
    np.testing.assert_allclose(act, np.clip([(p[3] - p[2]) / FAM.max_action, (p[2] - p[1]) / FAM.max_action], -1, 1))
    for part in (batch.rl, batch.context):
        for i in range(2):  # uniform over the episode's steps: several distinct steps, first and last included
            xs = {tuple(np.round(x, 4)) for x in part.next_obs[i]}
            assert len(xs) >= 2
    assert {tuple(np.round(x, 4)) for x in batch.rl.next_obs[0]} == {tuple(np.round(x, 4)) for x in p[1:]}


def test_ser_annealing_is_read_at_the_given_iteration_and_state_round_trips():
    rl, _ = _ser_buffer()
    r = SingleEpisodeRelabeling(SERConfig(k=1.0, k_anneal_iterations=4), ctx_of(rl))
    assert r.sample(np.array([0, 1]), np.random.default_rng(0), 0)[0].relabeled.all()
    assert not r.sample(np.array([0, 1]), np.random.default_rng(0), 4)[0].relabeled.any()
    r.observe(np.array([1]), episodes([np.array([[0, 0], [1.0, 0]], np.float32)], horizon=1))  # success
    state = r.state_dict()
    np.testing.assert_array_equal(state["true_rewarded"], [False, True])
    fresh = SingleEpisodeRelabeling(SERConfig(k=1.0, only_unrewarded=True), ctx_of(rl))
    fresh.load_state_dict(state)
    np.testing.assert_array_equal(fresh.true_rewarded, [False, True])
    state["true_rewarded"][0] = True
    assert not fresh.true_rewarded[0], "the loaded state is a copy"
    np.testing.assert_array_equal(fresh.sample(np.array([0, 1]), np.random.default_rng(0), 0)[0].relabeled, [1, 0])


def _one_step_paths(xs: list[float]) -> list[np.ndarray]:
    """One-step episodes from the origin to (x, 0.25): with cells of 0.5, episode i ends in its own cell."""
    return [np.array([[0, 0], [x, 0.25]], np.float32) for x in xs]


def _ec(seed: int = 0, **cfg) -> EpisodeClustering:
    rl = TaskReplay(2, 100, 2, 2, FAM.reward_kinds)
    settings = {"k": 1.0, "ec_cell_size": 0.5, "ec_exploration_ratio": 1.0, **cfg}
    return EpisodeClustering(ECConfig(**settings), ctx_of(rl, seed=seed))


def test_ec_settings_accept_one_and_reject_zero_with_the_field_named():
    from metarelabel.config import ConfigError

    ECConfig(ec_max_cells=1, ec_buffer_size=1, ec_exploration_ratio=0.0).check()
    for name in ("ec_max_cells", "ec_buffer_size"):
        with pytest.raises(ConfigError, match=rf"^{name}: must be > 0, got 0$"):
            ECConfig(**{name: 0}).check()
    with pytest.raises(ConfigError, match="^ec_exploration_ratio: "):
        ECConfig(ec_exploration_ratio=-0.5).check()


def test_ec_exploratory_episodes_are_other_episodes_uniformly():
    shifts = []
    for seed in range(30):
        ec = _ec(seed)
        n = 4
        ec.observe(np.zeros(n, np.int64), episodes(_one_step_paths([0.25 + 0.5 * i for i in range(n)]), horizon=1))
        assert ec.buffers.sizes[:n].tolist() == [2] * n  # its own episode plus one other
        got = []
        for row in range(n):
            x = ec.buffers.gather(np.array([row]), np.array([[0, 1]]), "dense").next_obs[0, :, 0]
            src = sorted(int(v // 0.5) for v in x)
            assert row in src
            other = src[0] if src[1] == row else src[1]
            got.append((other - row) % n)
        shifts.append(got)
    s = np.array(shifts)
    assert (s != 0).all(), "an episode is never its own exploratory partner"
    counts = np.bincount(s.ravel(), minlength=4)[1:]
    assert ((counts - 40) ** 2 / 40).sum() < 13.8  # chi-square, 2 dof, 0.1%: uniform over the other episodes
    assert (s == s[:, :1]).all(1).sum() < 10, "partners are drawn independently per episode"


def test_ec_exploration_ratio_counts_single_episodes_and_consumes_no_randomness_at_zero():
    ec = _ec(0, ec_exploration_ratio=1.5)
    n = 40
    ec.observe(np.zeros(n, np.int64), episodes(_one_step_paths([0.25] * n), horizon=1))
    assert 48 <= ec.buffers.sizes[0] - n <= 72  # 1.5 extra per episode on average (all into the one cell)
    two = _ec(0)  # ratio 1 with two episodes: each cell gets the other one too
    two.observe(np.zeros(2, np.int64), episodes(_one_step_paths([0.25, 0.75]), horizon=1))
    assert two.buffers.sizes[:2].tolist() == [2, 2]
    single = _ec(0)
    single.observe(np.zeros(1, np.int64), episodes(_one_step_paths([0.25]), horizon=1))
    assert single.buffers.sizes[0] == 1
    none = _ec(0, ec_exploration_ratio=0.0)
    before = none.rng.bit_generator.state
    none.observe(np.zeros(3, np.int64), episodes(_one_step_paths([0.25, 0.75, 1.25]), horizon=1))
    assert none.rng.bit_generator.state == before and none.buffers.sizes[:3].tolist() == [1, 1, 1]


def test_ec_drops_episodes_beyond_max_cells_and_counts_them():
    ec = _ec(0, ec_max_cells=2, ec_exploration_ratio=0.0)
    assert ec.dropped == 0
    ec.observe(np.zeros(3, np.int64), episodes(_one_step_paths([0.25, 0.75, 1.25]), horizon=1))
    assert ec.cell_keys == {(0, 0): 0, (1, 0): 1} and ec.buffers.sizes.tolist() == [1, 1]
    ec.observe(np.zeros(2, np.int64), episodes(_one_step_paths([1.75, 0.25]), horizon=1))
    assert ec.dropped == 2 and ec.buffers.sizes.tolist() == [2, 1]


def test_ec_gives_the_family_the_last_valid_transition_and_its_state_round_trips():
    fam = RecordingRobot()
    rl = TaskReplay(2, 100, 2, 2, FAM.reward_kinds)
    rl.add(np.array([0, 1]), episodes(_one_step_paths([0.25, 0.75]), horizon=1))
    ctx = StrategyContext(**{**ctx_of(rl, seed=2).__dict__, "family": fam})
    ec = EpisodeClustering(ECConfig(k=1.0, ec_cell_size=0.5, ec_max_cells=2), ctx)
    p = np.array([[0, 0], [0.2, 0.1], [0.3, 0.2]], np.float32)
    ec.observe(np.array([0, 1, 0, 1]), episodes([p, p[:2], *_one_step_paths([1.25, 1.75])], horizon=2))
    obs, act, nxt = fam.calls[0]  # the fourth episode's cell (3, 0) is one too many: dropped
    np.testing.assert_allclose(obs, [p[1], p[0], [0, 0], [0, 0]], atol=1e-6)
    np.testing.assert_allclose(nxt, [p[2], p[1], [1.25, 0.25], [1.75, 0.25]], atol=1e-6)
    np.testing.assert_allclose(
        act[:2], np.clip(np.stack([p[2] - p[1], p[1] - p[0]]) / FAM.max_action, -1, 1), atol=1e-6
    )
    state = ec.state_dict()
    fresh = EpisodeClustering(ECConfig(k=1.0, ec_cell_size=0.5, ec_max_cells=2), ctx_of(rl, seed=2))
    fresh.load_state_dict(state)
    assert fresh.cell_keys == ec.cell_keys and fresh.dropped == ec.dropped == 1
    np.testing.assert_array_equal(fresh.cell_tasks, ec.cell_tasks)
    np.testing.assert_array_equal(fresh.buffers.sizes, ec.buffers.sizes)
    fresh.rng = np.random.default_rng(0)
    ec.rng = np.random.default_rng(0)
    a, _ = ec.sample(np.array([0, 1]), np.random.default_rng(5), 0)
    b, _ = fresh.sample(np.array([0, 1]), np.random.default_rng(5), 0)
    np.testing.assert_array_equal(a.tasks, b.tasks)
    np.testing.assert_array_equal(a.rl.next_obs, b.rl.next_obs)


def test_ec_sample_relabels_only_its_slots_with_both_reward_kinds_and_anneals():
    rl = TaskReplay(2, 100, 2, 2, FAM.reward_kinds)
    rl.add(np.array([0, 1]), episodes(_one_step_paths([0.25, 0.75]), horizon=1))
    ctx = StrategyContext(**{**ctx_of(rl, seed=4).__dict__, "context_reward": "sparse", "rl_reward": "dense"})
    ec = EpisodeClustering(ECConfig(k=0.5, ec_cell_size=0.5, ec_exploration_ratio=0.0, k_anneal_iterations=10), ctx)
    empty, _ = ec.sample(np.array([0, 1, 0]), np.random.default_rng(0), 0)
    assert not empty.relabeled.any(), "no hindsight buffer yet: nothing to relabel into"
    ec.observe(np.array([0]), episodes([np.array([[0, 0], [0.3, 0.3]], np.float32)], horizon=1))
    assert ec.buffers.sizes[0] == 1  # a buffer with a single transition is usable
    ids = np.arange(20) % 2
    batch, _ = ec.sample(ids, np.random.default_rng(1), 0)
    m = batch.relabeled
    assert 0 < m.sum() < 20
    centre = np.array([0.25, 0.25])
    np.testing.assert_allclose(batch.tasks[m], np.tile(centre, (m.sum(), 1)))
    np.testing.assert_allclose(batch.rl.next_obs[m], 0.3, atol=1e-6)  # the one hindsight transition
    np.testing.assert_allclose(batch.rl.reward[m], -np.linalg.norm([0.05, 0.05]), atol=1e-6)  # dense
    np.testing.assert_allclose(batch.context.reward[m], 1 - np.linalg.norm([0.05, 0.05]), atol=1e-6)  # sparse
    np.testing.assert_allclose(batch.tasks[~m], TRAIN[ids[~m]])
    np.testing.assert_allclose(batch.rl.next_obs[~m][..., 1], 0.25)  # the real buffers' transitions
    assert not ec.sample(ids, np.random.default_rng(1), 10)[0].relabeled.any(), "K annealed to 0 at iteration 10"


def test_no_relabel_batch_is_the_standard_batches_under_the_sampled_tasks_with_no_slot_relabelled():
    """``none``: the task ids' own train tasks, a bool mask that is False everywhere, and exactly the RL and context
    batches that ``standard_batches`` draws from the same RNG state."""
    from metarelabel.relabel import NoRelabel
    from metarelabel.relabel.base import standard_batches

    rl = TaskReplay(2, 100, 2, 2, FAM.reward_kinds)
    p = np.array([[0, 0], [0.5, 0], [1.0, 0]], np.float32)
    rl.add(np.array([0, 1]), episodes([p, p], horizon=2))
    ctx = ctx_of(rl)
    ids = np.array([1, 0, 1])
    batch, info = NoRelabel(NoRelabel.config_class(), ctx).sample(ids, np.random.default_rng(4), iteration=3)
    assert info == {}
    np.testing.assert_array_equal(batch.task_ids, ids)
    np.testing.assert_array_equal(batch.tasks, TRAIN[[1, 0, 1]])
    assert batch.relabeled.dtype == np.bool_ and batch.relabeled.shape == (3,) and not batch.relabeled.any()
    want_rl, want_ctx = standard_batches(ctx, ids, np.random.default_rng(4))
    for f in ("obs", "action", "reward", "next_obs"):
        np.testing.assert_array_equal(getattr(batch.rl, f), getattr(want_rl, f))
        np.testing.assert_array_equal(getattr(batch.context, f), getattr(want_ctx, f))
