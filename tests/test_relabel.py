"""Relabeling strategies: hand-computed relabels on tiny episodes, K = 0 / K = 1, EC's discretisation, settings."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from metarelabel import apply_overrides, make_config, validate
from metarelabel.algorithms import ALGORITHMS
from metarelabel.config import ConfigError, StrategyConfig
from metarelabel.data.replay import TaskReplay
from metarelabel.data.types import Episodes
from metarelabel.envs.point_robot import PointRobot
from metarelabel.relabel import (
    ECConfig,
    EpisodeClustering,
    NoRelabel,
    Relabeler,
    SERConfig,
    SingleEpisodeRelabeling,
    StrategyContext,
)
from tests.test_config_cli import TINY

FAM = PointRobot(goal_radius=1.0)
TRAIN_TASKS = np.array([[1.0, 0.0], [0.0, 1.0]])


def straight_episodes(ends: np.ndarray, length: int = 4) -> Episodes:
    """Episodes moving in a straight line from (0, 0) to ``ends`` [n, 2] in ``length`` equal steps."""
    n = len(ends)
    frac = np.arange(length + 1) / length
    pos = (frac[None, :, None] * ends[:, None, :]).astype(np.float32)  # [n, L+1, 2]
    obs, nxt = pos[:, :-1], pos[:, 1:]
    act = ((nxt - obs) / FAM.max_action).astype(np.float32)
    tasks = TRAIN_TASKS[np.arange(n) % 2][:, None, :]
    rewards = {k: FAM.reward(tasks, obs, act, nxt, k) for k in FAM.reward_kinds}
    z = np.zeros((n, length), bool)
    trunc = z.copy()
    trunc[:, -1] = True
    zf = np.zeros((n, length), np.float32)
    return Episodes(
        obs=obs,
        action=act,
        pre_tanh=np.arctanh(np.clip(act, -0.999, 0.999)),
        rewards=rewards,
        next_obs=nxt,
        terminated=z,
        truncated=trunc,
        log_prob=zf,
        success=FAM.success(tasks, obs, act, nxt),
        valid=~z,
    )


def context(rl: TaskReplay, batch: int = 16, ctx: int = 8, kind: str = "sparse", seed: int = 0) -> StrategyContext:
    return StrategyContext(
        family=FAM,
        train_tasks=TRAIN_TASKS,
        rl=rl,
        encoder=rl,
        batch_size=batch,
        context_size=ctx,
        rl_reward=kind,
        context_reward=kind,
        reward_fn=FAM.reward,
        device=torch.device("cpu"),
        rng=np.random.default_rng(seed),
        torch_rng=torch.Generator().manual_seed(seed),
    )


def make(cls: type[Relabeler], rl: TaskReplay, cfg: StrategyConfig | None = None) -> Relabeler:
    return cls(cfg if cfg is not None else cls.config_class(), context(rl))


def filled_buffer(ends: np.ndarray) -> TaskReplay:
    rl = TaskReplay(2, 1000, 2, 2, FAM.reward_kinds)
    rl.add(np.arange(len(ends)) % 2, straight_episodes(ends))
    return rl


def test_ser_k1_relabels_every_slot_under_the_final_state():
    # task 0 has one episode ending at (0.4, 0), task 1 one ending at (0, -0.8): nowhere near their true goals
    rl = filled_buffer(np.array([[0.4, 0.0], [0.0, -0.8]]))
    r = make(SingleEpisodeRelabeling, rl, SERConfig(k=1.0))
    ids = np.array([0, 1, 1, 0])
    batch, info = r.sample(ids, np.random.default_rng(1), iteration=0)
    assert batch.relabeled.all() and info["relabel/fraction"] == 1.0
    np.testing.assert_allclose(batch.tasks, [[0.4, 0.0], [0.0, -0.8], [0.0, -0.8], [0.4, 0.0]], atol=1e-6)
    for part in (batch.rl, batch.context):
        # every transition comes from the slot's own single episode (points on the segment to its end)
        ends = batch.tasks[:, None, :]
        cross = part.next_obs[..., 0] * ends[..., 1] - part.next_obs[..., 1] * ends[..., 0]
        np.testing.assert_allclose(cross, 0.0, atol=1e-6)
        # rewards are the family's sparse reward under the hindsight task, computed independently here
        d = np.linalg.norm(part.next_obs - ends, axis=-1)
        np.testing.assert_allclose(part.reward, np.where(d <= 0.2, 1 - d, 0.0), atol=1e-6)
    # the final transition reaches the hindsight goal exactly: some reward 1.0 appears in a batch of 16 of 4 steps
    assert np.isclose(batch.rl.reward, 1.0).any()
    assert info["relabel/hindsight_success_share"] == 1.0
    np.testing.assert_allclose(info["relabel/task_distance"], np.mean([0.4, 0.8, 0.8, 0.4]), atol=1e-6)


def test_ser_future_picks_a_state_of_the_episode():
    rl = filled_buffer(np.array([[0.4, 0.0], [0.0, -0.8]]))
    r = make(SingleEpisodeRelabeling, rl, SERConfig(k=1.0, hindsight_state="future"))
    batch, _ = r.sample(np.zeros(50, np.int64), np.random.default_rng(1), iteration=0)
    assert set(np.round(batch.tasks[:, 0], 4)) <= {0.1, 0.2, 0.3, 0.4} and len(set(batch.tasks[:, 0])) > 1


def test_ser_k0_equals_none_and_k_anneals():
    rl = filled_buffer(np.array([[0.4, 0.0], [0.0, -0.8]]))
    ids = np.array([0, 1, 0])
    none = make(NoRelabel, rl)
    ser = make(SingleEpisodeRelabeling, rl, SERConfig(k=0.0))
    a, _ = none.sample(ids, np.random.default_rng(3), 0)
    b, _ = ser.sample(ids, np.random.default_rng(3), 0)
    for f in ("obs", "action", "reward", "next_obs"):
        np.testing.assert_array_equal(getattr(a.rl, f), getattr(b.rl, f))
        np.testing.assert_array_equal(getattr(a.context, f), getattr(b.context, f))
    annealed = SERConfig(k=0.8, k_anneal_iterations=10)
    assert [annealed.k_at(i) for i in (0, 5, 10, 20)] == pytest.approx([0.8, 0.4, 0.0, 0.0])


def test_ser_only_unrewarded_skips_tasks_with_true_reward():
    ends = np.array([[1.0, 0.0], [0.0, -0.8]])  # task 0 reaches its true goal (1, 0); task 1 never does
    rl = filled_buffer(ends)
    r = make(SingleEpisodeRelabeling, rl, SERConfig(k=1.0, only_unrewarded=True))
    r.observe(np.array([0, 1]), straight_episodes(ends))
    batch, _ = r.sample(np.array([0, 1, 0, 1]), np.random.default_rng(1), 0)
    np.testing.assert_array_equal(batch.relabeled, [False, True, False, True])
    np.testing.assert_allclose(batch.tasks[0], TRAIN_TASKS[0])


def test_ec_buffers_receive_what_the_discretisation_says():
    ends = np.array([[0.45, 0.05], [0.5, 0.1], [-0.3, 0.7]])  # cells (2, 0), (2, 0), (-2, 3) for size 0.2
    rl = filled_buffer(ends)
    cfg = ECConfig(k=1.0, ec_cell_size=0.2, ec_exploration_ratio=0.0)
    ec = make(EpisodeClustering, rl, cfg)
    ec.observe(np.array([0, 1, 0]), straight_episodes(ends))
    assert ec.cell_keys == {(2, 0): 0, (-2, 3): 1}
    np.testing.assert_allclose(ec.cell_tasks[:2], [[0.5, 0.1], [-0.3, 0.7]])
    assert list(ec.buffers.sizes[:3]) == [8, 4, 0]  # two 4-step episodes in cell (2,0), one in (-2,3)
    # stored rewards are the family's reward under the cell centre
    batch, info = ec.sample(np.array([0, 1]), np.random.default_rng(1), 0)
    assert batch.relabeled.all() and info["relabel/ec_cells"] == 2.0
    d = np.linalg.norm(batch.rl.next_obs - batch.tasks[:, None, :], axis=-1)
    np.testing.assert_allclose(batch.rl.reward, np.where(d <= 0.2, 1 - d, 0.0), atol=1e-6)
    # with exploration ratio 1 every episode brings one other episode into its cell: twice the data
    ec2 = make(EpisodeClustering, rl, replace(cfg, ec_exploration_ratio=1.0))
    ec2.observe(np.array([0, 1, 0]), straight_episodes(ends))
    assert list(ec2.buffers.sizes[:2]) == [16, 8]
    assert rl.sizes.tolist() == [8, 4], "the real buffers were not written"


def test_strategy_settings_are_their_own_and_checked():
    with pytest.raises(ConfigError, match=r"relabel.k: must be in \[0, 1\]"):
        validate(apply_overrides(make_config("point-robot-far", algo="htr-ser"), {"relabel.k": "1.5"}))
    with pytest.raises(ConfigError, match=r"relabel.ec_cell_size: must be > 0"):
        validate(apply_overrides(make_config("point-robot-far", algo="htr-ec"), {"relabel.ec_cell_size": "0"}))
    # a setting the chosen strategy does not use is an error naming whose setting it is
    with pytest.raises(ConfigError, match=r"relabel.hindsight_state is not a setting of htr-ec .*htr-ser"):
        apply_overrides(make_config("point-robot-far", algo="htr-ec"), {"relabel.hindsight_state": "future"})
    with pytest.raises(ConfigError, match=r"relabel.k is not a setting of pearl .*htr-ser, htr-ec"):
        apply_overrides(make_config("point-robot-far"), {"relabel.k": "0.5"})
    with pytest.raises(ConfigError, match="relabel.cell_sise"):
        apply_overrides(make_config("point-robot-far", algo="htr-ec"), {"relabel.cell_sise": "0.5"})
    cfg = make_config("point-robot-far", algo="ec")  # aliases resolve to the registered name
    assert cfg.algo == "htr-ec" and type(cfg.relabel) is ECConfig
    assert (cfg.reward.rl, cfg.reward.context) == ("sparse", "sparse")
    # switching the algorithm keeps the settings both strategies share
    ser = apply_overrides(cfg, {"relabel.hindsight_state": "future", "algo": "htr-ser"})  # algo is applied first
    assert type(ser.relabel) is SERConfig and ser.relabel.hindsight_state == "future"
    ser = apply_overrides(apply_overrides(cfg, {"relabel.k": "0.3"}), {"algo": "htr-ser"})
    assert ser.relabel.k == 0.3


def _rows(run: Path, drop_prefix: tuple[str, ...] = ("time/", "relabel/")) -> list[list[str]]:
    header, *body = (run / "progress.csv").read_text().splitlines()
    keep = [i for i, c in enumerate(header.split(",")) if not c.startswith(drop_prefix)]
    return [[r.split(",")[i] for i in keep] for r in body]


@pytest.mark.parametrize("algo", ["htr-ser", "htr-ec"])
def test_k0_runs_are_bit_identical_to_pearl(tmp_path, algo):
    from metarelabel import train

    base = {**TINY, "reward.rl": "sparse", "reward.context": "sparse", "reward.eval": "sparse"}
    train(apply_overrides(make_config("point-robot", algo="pearl"), base), run_dir=tmp_path / "p", quiet=True)
    cfg = apply_overrides(make_config("point-robot", algo=algo), {**base, "relabel.k": "0"})
    train(cfg, run_dir=tmp_path / "h", quiet=True)
    assert _rows(tmp_path / "p") == _rows(tmp_path / "h")


@pytest.mark.parametrize("name", [n for a in ALGORITHMS.values() for n in (a.name, *a.aliases)])
def test_cli_smoke_every_algorithm_and_alias(tmp_path, name):
    from metarelabel.algorithms import get_algorithm
    from metarelabel.cli import main

    overrides = [f"{k}={v}" for k, v in TINY.items()]
    args = ["train", "--family", "point-robot-far", "--algo", name, *overrides]
    assert main([*args, "--run-dir", str(tmp_path / "r"), "--quiet"]) == 0
    header = (tmp_path / "r" / "progress.csv").read_text().splitlines()[0]
    has_relabel_columns = any(c.startswith("relabel/") for c in header.split(","))
    assert has_relabel_columns == (get_algorithm(name).strategy is not NoRelabel)


@pytest.mark.parametrize(("success_radius", "expected"), [(0.5, 1.0), (0.01, 0.0)])
def test_collect_metrics_count_episodes_that_reach_their_true_goal(success_radius, expected):
    """Goals at radius 0.1: with a success radius of 0.5 the first step of every episode is inside (|s'| <= 0.15),
    with 0.01 essentially no episode gets there. Both exploration metrics must say so."""
    from metarelabel.train import Trainer

    cfg = apply_overrides(
        make_config("point-robot", preset="fast"),
        {**TINY, "env.params": f'{{"goal_radius": 0.1, "success_radius": {success_radius}}}'},
    )
    tr = Trainer.create(cfg)
    before = tr.collect_metrics()
    assert np.isnan(before["collect/success_episodes"]) and before["collect/train_tasks_found"] == 0.0
    tr.collect_iteration()
    m = tr.collect_metrics()
    # 4 tasks x 2 initial episodes, then 2 tasks x 3 episodes
    assert tr.collect_hits[1] == 4 * 2 + 2 * 3
    assert m["collect/success_episodes"] == expected
    assert m["collect/train_tasks_found"] == expected


@pytest.mark.parametrize("family", ["ant-goal-semicircle", "wheeled-goal", "cheetah-vel"])
def test_rewarded_means_success_not_nonzero_reward(family):
    """On these families the sparse reward is non-zero on (nearly) every step (a survive bonus or a control cost),
    so `reward != 0` would call every task rewarded after one episode and HTR-SER's only_unrewarded would never
    relabel. "Rewarded" is the family's success test instead, for the flag and for the Fig. 10 diagnostics."""
    from metarelabel.train import Trainer

    overrides = {**TINY, "reward.rl": "sparse", "reward.context": "sparse", "reward.eval": "sparse"}
    cfg = apply_overrides(make_config(family, algo="htr-ser"), {**overrides, "relabel.only_unrewarded": "true"})
    tr = Trainer.create(cfg)
    tr.collect_iteration()
    rl = tr.rl_buffer.sample(np.arange(4), 64, np.random.default_rng(0), "sparse")
    assert (rl.reward != 0).mean() > 0.9, "the premise: sparse rewards are non-zero almost everywhere"
    stored = tr.rl_buffer.state_dict()
    slots = np.arange(stored["success"].shape[1])[None, :] < tr.rl_buffer.sizes[:, None]
    some_step_succeeded = (stored["success"] & slots).any(1)  # the success test, per step
    np.testing.assert_array_equal(tr.relabeler.true_rewarded, some_step_succeeded)
    assert not tr.relabeler.true_rewarded.all()
    batch, info = tr.relabeler.sample(np.arange(4), np.random.default_rng(1), 0)
    true_slots = ~batch.relabeled
    success = tr.family.success(batch.tasks[:, None], batch.rl.obs, batch.rl.action, batch.rl.next_obs)
    assert info["relabel/success_true"] == pytest.approx(success[true_slots].sum() / success.size)
    assert info["relabel/success_true"] < 0.5 < (batch.rl.reward[true_slots] != 0).mean()
