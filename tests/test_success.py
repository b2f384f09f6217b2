"""What success means, family by family (``docs/envs.md``, "What success means").

Tasks that are *kept* (a target velocity, a direction, running forward) succeed when the per-step success held on at
least ``success_fraction`` (0.8) of the steps of the episode's second half; goal tasks succeed when some step
reached the goal (the goal-reaching papers' definition). The oracle episodes here are hand-built velocity traces:
positions written into otherwise zero observations, so that each family's own finite difference reads the trace
back. The registry-wide properties of ``episode_success`` are in ``tests/test_family_contract.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from metarelabel.envs import TaskFamily, make_family
from metarelabel.envs.helpers import check_fraction, sustained_success
from metarelabel.envs.mixins import SustainedSuccessMixin
from metarelabel.envs.registry import family_names

L = 200  # every family below has PEARL's horizon of 200 steps
SUSTAINED = frozenset(
    {
        "cheetah-vel",
        "cheetah-dir",
        "cheetah-negated-joints",
        "ant-dir",
        "ant-negated-joints",
        "humanoid-dir",
        "hopper-params",
        "walker2d-params",
    }
)
"""Families whose episode success is sustained tracking; every other registered family keeps "some step reached"."""
POSITION = {
    "cheetah-vel": slice(17, 18),
    "cheetah-dir": slice(17, 18),
    "cheetah-negated-joints": slice(17, 18),
    "hopper-params": slice(11, 12),
    "walker2d-params": slice(17, 18),
    "ant-dir": slice(0, 2),
    "ant-negated-joints": slice(0, 2),
    "humanoid-dir": slice(376, 378),
}
"""Where each family's observation holds the position its velocity is the finite difference of."""


def transitions(fam: TaskFamily, name: str, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(obs, action, next_obs)`` ``[n, L', ...]`` whose finite-difference velocity is ``velocity`` ``[n, L', d]``."""
    n, steps, _ = velocity.shape
    pos = np.concatenate([np.zeros((n, 1, velocity.shape[-1])), np.cumsum(velocity * fam.dt, axis=1)], axis=1)  # type: ignore[attr-defined]
    obs = np.zeros((n, steps + 1, fam.obs_dim), np.float32)
    obs[..., POSITION[name]] = pos
    return obs[:, :-1], np.zeros((n, steps, fam.action_dim), np.float32), obs[:, 1:]


def episodes(
    fam: TaskFamily, name: str, task: np.ndarray, velocity: np.ndarray, lengths: np.ndarray | None = None
) -> np.ndarray:
    """Episode success of velocity traces ``[n, L, d]`` under one ``task``, each valid for its ``lengths`` steps."""
    velocity = np.asarray(velocity, np.float64)
    n, steps = velocity.shape[:2]
    obs, act, nxt = transitions(fam, name, velocity)
    step = fam.success(np.broadcast_to(np.asarray(task, np.float64), (n, steps, fam.task_dim)), obs, act, nxt)
    valid = np.arange(steps)[None] < (np.full(n, steps) if lengths is None else np.asarray(lengths))[:, None]
    out = fam.episode_success(step & valid, valid)
    assert out.dtype == bool and out.shape == (n,)
    return out


def reached(fam: TaskFamily, name: str, task: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """The old definition on the same traces: some step passed the per-step success test."""
    velocity = np.asarray(velocity, np.float64)
    n, steps = velocity.shape[:2]
    obs, act, nxt = transitions(fam, name, velocity)
    step = fam.success(np.broadcast_to(np.asarray(task, np.float64), (n, steps, fam.task_dim)), obs, act, nxt)
    return TaskFamily.episode_success(fam, step, np.ones((n, steps), bool))


def planar(speed: np.ndarray | float, angle: np.ndarray | float) -> np.ndarray:
    """``[L, 2]`` velocities of the given speed(s) and heading(s)."""
    speed, angle = np.broadcast_to(speed, (L,)), np.broadcast_to(angle, (L,))
    return np.stack([speed * np.cos(angle), speed * np.sin(angle)], axis=-1)


# ------------------------------------------------------------------------------------------------ the table


def test_which_families_sustain_and_which_reach() -> None:
    for name in family_names():
        fam = make_family(name)
        flags = np.zeros((2, fam.horizon), bool)
        flags[0, 3] = True  # one step inside the success region, early
        valid = np.ones_like(flags)
        expected = [name not in SUSTAINED, False]  # goal families: reached once is success (HTR, DRaT)
        assert fam.episode_success(flags, valid).tolist() == expected, name


TOLERANCES = {
    "cheetah-vel": {"success_radius": 0.3},
    "cheetah-dir": {"success_speed": 1.0},
    "cheetah-negated-joints": {"success_speed": 1.0},
    "ant-dir": {"success_speed": 0.5, "angle_tol": math.pi / 4},
    "ant-negated-joints": {"success_speed": 0.5},
    "humanoid-dir": {"success_speed": 0.3, "angle_tol": math.pi / 6},
    "hopper-params": {"success_speed": 1.0},
    "walker2d-params": {"success_speed": 1.0},
}
"""The per-step tolerances of ``docs/envs.md``'s table (the episode fraction is 0.8 everywhere)."""


@pytest.mark.parametrize("name", sorted(SUSTAINED))
def test_documented_tolerances(name: str) -> None:
    fam = make_family(name)
    assert {k: getattr(fam, k) for k in TOLERANCES[name]} == pytest.approx(TOLERANCES[name])


@pytest.mark.parametrize("name", sorted(SUSTAINED))
def test_success_fraction_is_a_checked_argument(name: str) -> None:
    fam = make_family(name)
    assert isinstance(fam, SustainedSuccessMixin) and fam.success_fraction == 0.8
    assert f"success_fraction={fam.success_fraction!r}" in repr(fam)  # type: ignore[attr-defined]
    assert make_family(name, success_fraction=1.0).success_fraction == 1.0  # type: ignore[attr-defined]
    for bad in (0.0, -0.1, 1.01, math.nan, math.inf, True, None, "high"):
        with pytest.raises(ValueError, match="success_fraction"):
            make_family(name, success_fraction=bad)


def test_sustained_success_counts_the_second_half() -> None:
    assert check_fraction(0.8, "f") == 0.8 and check_fraction(1, "f") == 1.0
    flags = np.zeros((4, 10), bool)
    flags[0, 5:] = True  # the whole second half
    flags[1, :5] = True  # the whole first half only
    flags[2, 6:] = True  # 4 of the 5 second-half steps: 0.8
    flags[3, 7:] = True  # 3 of 5
    valid = np.ones_like(flags)
    assert sustained_success(flags, valid, 0.8).tolist() == [True, False, True, False]
    assert sustained_success(flags, valid, 1.0).tolist() == [True, False, False, False]
    assert sustained_success(flags, valid, 0.6).tolist() == [True, False, True, True]
    assert sustained_success(flags, valid, 0.7).tolist() == [True, False, True, False]  # 3.5 steps: 4 needed
    # odd length: the second half of 5 steps is steps 2, 3, 4
    assert sustained_success(np.array([[False, False, True, True, True]]), np.ones((1, 5), bool), 1.0).tolist() == [
        True
    ]
    # steps after a termination are failed steps; an episode shorter than half the horizon fails
    short = np.arange(10)[None] < np.array([[10], [9], [8], [4]])
    assert sustained_success(np.ones((4, 10), bool), short, 0.8).tolist() == [True, True, False, False]
    assert sustained_success(np.zeros((2, 0), bool), np.zeros((2, 0), bool), 0.8).tolist() == [False, False]
    with pytest.raises(ValueError, match=r"\[n, L\]"):
        sustained_success(np.ones(10, bool), np.ones(10, bool), 0.8)


# ------------------------------------------------------------------------------------------------ cheetah-vel


def test_cheetah_vel_passing_through_the_target_is_not_tracking_it() -> None:
    name, fam = "cheetah-vel", make_family("cheetah-vel")
    target = np.array([1.5])
    t = np.arange(L)
    ramp = np.linspace(0.0, 3.0, L)  # accelerates through 1.5 m/s around step 100
    settle = np.minimum(t / 60.0, 1.0) * 1.5 + 0.2 * np.sin(t) * (t >= 60)  # reaches 1.5, then holds it +- 0.2
    first_half = np.where(t < L // 2, 1.5, 0.0)  # tracks it, then stops
    late = np.where(t < 150, 0.0, 1.5)  # only the last quarter
    traces = np.stack([ramp, settle, first_half, late])[..., None]
    assert reached(fam, name, target, traces).tolist() == [True, True, True, True]  # the old definition
    assert episodes(fam, name, target, traces).tolist() == [False, True, False, False]


def test_cheetah_vel_tolerance_and_fraction() -> None:
    name, fam = "cheetah-vel", make_family("cheetah-vel")
    target = np.array([2.0])
    steady = np.full((4, L), 2.0)
    steady[0] += 0.28  # inside success_radius = 0.3
    steady[1] += 0.32  # outside
    steady[2, 100:120] = 3.0  # 80 of the 100 second-half steps inside: enough
    steady[3, 100:121] = 3.0  # 79: not enough
    assert episodes(fam, name, target, steady[..., None]).tolist() == [True, False, True, False]
    strict = make_family(name, success_fraction=1.0)
    assert episodes(strict, name, target, steady[..., None]).tolist() == [True, False, False, False]
    wide = make_family(name, success_radius=0.5)
    assert episodes(wide, name, target, steady[..., None]).tolist() == [True, True, True, False]


# ------------------------------------------------------------------------------------------------ cheetah-dir


def test_cheetah_dir_means_running_that_way() -> None:
    name, fam = "cheetah-dir", make_family("cheetah-dir")
    t = np.arange(L)
    traces = np.stack(
        [
            np.full(L, 3.0),  # runs forward
            np.full(L, 0.5),  # creeps forward: slower than success_speed = 1 m/s
            1.5 * np.sin(2 * np.pi * t / 10),  # random-like back and forth, faster than 1 m/s half of the time
            np.where(t < L // 2, 3.0, 0.0),  # runs forward, then stops
            np.full(L, 1.02),  # just above the speed
            np.full(L, 0.98),  # just below
        ]
    )[..., None]
    assert reached(fam, name, np.array([1.0]), traces).tolist() == [True, False, True, True, True, False]
    assert episodes(fam, name, np.array([1.0]), traces).tolist() == [True, False, False, False, True, False]
    assert not episodes(fam, name, np.array([-1.0]), traces).any()  # none ran backward
    assert episodes(fam, name, np.array([-1.0]), -traces).tolist() == [True, False, False, False, True, False]


def test_cheetah_dir_hindsight_task_is_a_success_of_fast_transitions() -> None:
    name, fam = "cheetah-dir", make_family("cheetah-dir")
    v = np.array([[[3.0], [-2.0], [0.5], [-0.5]]])  # two fast, two slow transitions
    obs, act, nxt = transitions(fam, name, v)
    hind = fam.hindsight_task(obs, act, nxt)
    assert hind[0, :, 0].tolist() == [1.0, -1.0, 1.0, -1.0]
    assert fam.success(hind, obs, act, nxt)[0].tolist() == [True, True, False, False]
    for task in ([1.0], [-1.0]):  # a slow transition solves neither task
        assert not fam.success(np.array(task), obs, act, nxt)[0, 2:].any()


# ------------------------------------------------------------------------------------------------ 2-D directions


@pytest.mark.parametrize(("name", "speed"), [("ant-dir", 1.0), ("humanoid-dir", 0.6)])
def test_direction_families_mean_moving_that_way(name: str, speed: float) -> None:
    fam = make_family(name)
    theta = 2.0
    t = np.arange(L)
    tol = fam.angle_tol  # type: ignore[attr-defined]
    fast = fam.success_speed + 0.3  # type: ignore[attr-defined]
    traces = np.stack(
        [
            planar(speed, theta),  # on course
            planar(speed + 0.3 * np.sin(t), theta + 0.5 * tol * np.sin(1.3 * t)),  # a wobbling gait on course
            planar(fast, theta + tol - 0.05),  # inside the angle tolerance
            planar(fast, theta + tol + 0.05),  # outside it
            planar(fam.success_speed - 0.05, theta),  # type: ignore[attr-defined]  # too slow
            planar(speed, theta + math.pi),  # the opposite way
            planar(np.where(t < L // 2, speed, 0.0), theta),  # on course, then stands still
            planar(speed, theta),  # on course, falls at step 120
            planar(speed, theta),  # on course, falls at step 185
        ]
    )
    lengths = np.array([L] * 7 + [120, 185])
    assert episodes(fam, name, np.array([theta]), traces, lengths).tolist() == [
        True,
        True,
        True,
        False,
        False,
        False,
        False,
        False,
        True,
    ]
    assert reached(fam, name, np.array([theta]), traces).tolist() == [True] * 3 + [False] * 3 + [True] * 3


@pytest.mark.parametrize("name", ["ant-dir", "humanoid-dir"])
def test_direction_hindsight_task_is_a_success_of_fast_transitions(name: str) -> None:
    fam = make_family(name)
    rng = np.random.default_rng(0)
    angles = rng.uniform(0, 2 * np.pi, 50)
    s = fam.success_speed  # type: ignore[attr-defined]
    for speed, expected in ((s + 0.2, True), (0.9 * s, False)):
        v = np.stack([speed * np.cos(angles), speed * np.sin(angles)], axis=-1)[:, None]
        obs, act, nxt = transitions(fam, name, v)
        hind = fam.hindsight_task(obs, act, nxt)
        np.testing.assert_allclose(np.cos(hind[:, 0, 0] - angles), 1.0, atol=1e-6)
        assert (fam.success(hind, obs, act, nxt) == expected).all()
        others = np.linspace(0, 2 * np.pi, 16, endpoint=False)[:, None, None, None]
        assert expected or not fam.success(others, obs[None], act[None], nxt[None]).any()  # slow: no task solved


# ------------------------------------------------------------------------------------------------ running forward


@pytest.mark.parametrize("name", ["cheetah-negated-joints", "ant-negated-joints", "hopper-params", "walker2d-params"])
def test_forward_families_mean_running_forward(name: str) -> None:
    fam = make_family(name)
    s = fam.success_speed  # type: ignore[attr-defined]
    task = fam.sample_tasks(np.random.default_rng(0)).train[0]
    t = np.arange(L)
    forward = np.stack(
        [
            np.full(L, s + 0.5),  # runs
            s + 0.5 + 0.4 * np.sin(t),  # runs, with a gait's swing
            np.full(L, s - 0.05),  # too slow
            np.where(t < L // 2, s + 0.5, 0.0),  # runs, then stops
            np.full(L, s + 0.5),  # runs, falls at step 150
        ]
    )
    d = POSITION[name].stop - POSITION[name].start
    traces = np.stack([forward] + [np.zeros_like(forward)] * (d - 1), axis=-1)  # planar robots: along +x
    lengths = np.array([L] * 4 + [150])
    assert episodes(fam, name, task, traces, lengths).tolist() == [True, True, False, False, False]


# ------------------------------------------------------------------------------------------------ goal families


@pytest.mark.parametrize("name", sorted(set(family_names()) - SUSTAINED))
def test_goal_families_keep_reached_once(name: str) -> None:
    """HTR and DRaT count an episode that reached the goal region at some step; it may leave again."""
    fam = make_family(name)
    rng = np.random.default_rng(0)
    lengths = rng.integers(0, fam.horizon + 1, 32)
    valid = np.arange(fam.horizon)[None] < lengths[:, None]
    flags = rng.random((32, fam.horizon)) < 0.02
    np.testing.assert_array_equal(fam.episode_success(flags, valid), (flags & valid).any(1))
