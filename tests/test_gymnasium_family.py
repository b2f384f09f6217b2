"""A Gymnasium id as a task family: Pendulum with per-task gravity, stepped through the vector API. The dynamics
of each sub-env follow its own task's ``g`` and the rewards equal Pendulum's formula, both computed by hand; a
family without a pure reward is refused up front by every algorithm that relabels; PEARL trains on it through the
CLI, from a task list and from a task callback."""

from __future__ import annotations

import numpy as np
import pytest

from metarelabel.algorithms import ALGORITHMS
from metarelabel.cli import main
from metarelabel.config import ConfigError
from metarelabel.config.presets import PRESETS, apply_overrides, make_config
from metarelabel.config.validate import validate
from metarelabel.envs import registry
from metarelabel.envs.gymnasium_family import GymTaskFamily
from metarelabel.extend import register_family
from metarelabel.logger import read_progress
from tests.test_config_cli import TINY

GS = (2.0, 4.0, 6.0, 8.0, 10.0, 12.0)


def pendulum_reward(tasks, obs, action, next_obs):
    """Pendulum-v1's reward from the observation before the step: -(th^2 + 0.1 thdot^2 + 0.001 u^2), u = 2a."""
    th = np.arctan2(obs[..., 1], obs[..., 0])
    u = 2.0 * np.clip(action[..., 0], -1.0, 1.0)
    return -(th**2 + 0.1 * obs[..., 2] ** 2 + 0.001 * u**2)


def pendulum(**kw) -> GymTaskFamily:
    return GymTaskFamily(env_id="Pendulum-v1", tasks=[{"g": g} for g in GS], **kw)


def test_each_sub_env_follows_its_own_task_and_rewards_are_pendulums():
    fam = pendulum(horizon=5, reward_fn=pendulum_reward)
    assert (fam.obs_dim, fam.action_dim, fam.task_dim, fam.horizon) == (3, 1, 1, 5)
    assert fam.capabilities == {"reward_fn"} and (fam.default_n_train, fam.default_n_test) == (5, 1)
    split = fam.sample_tasks(np.random.default_rng(0))
    both = np.concatenate([split.train, split.test])[:, 0]
    assert sorted(both) == sorted(GS)  # a shuffled partition of the list
    tasks = np.array([[2.0], [12.0], [6.0]])
    env = fam.make_env(3)
    obs = env.reset(tasks, np.random.default_rng(1))
    a = np.array([[0.5], [-1.0], [2.0]], np.float32)  # the last is clipped to 1
    for t in range(5):
        res = env.step(a)
        th, thdot = np.arctan2(obs[:, 1], obs[:, 0]), obs[:, 2].astype(np.float64)
        u = 2.0 * np.clip(a[:, 0], -1, 1)
        new_thdot = np.clip(thdot + (3 * tasks[:, 0] / 2 * np.sin(th) + 3.0 * u) * 0.05, -8, 8)  # m = l = 1
        new_th = th + new_thdot * 0.05
        np.testing.assert_allclose(res.next_obs[:, 2], new_thdot, atol=1e-5)
        np.testing.assert_allclose(res.next_obs[:, 0], np.cos(new_th), atol=1e-5)
        np.testing.assert_allclose(res.rewards["dense"], pendulum_reward(tasks, obs, a, res.next_obs), atol=1e-4)
        np.testing.assert_allclose(fam.reward(tasks, obs, a, res.next_obs), res.rewards["dense"], atol=1e-4)
        assert not res.terminated.any() and res.truncated.all() == (t == 4) and not res.success.any()
        obs = res.next_obs


def test_a_family_without_pure_reward_is_refused_by_every_relabelling_algorithm(monkeypatch):
    monkeypatch.setattr(registry, "FAMILIES", dict(registry.FAMILIES))
    monkeypatch.setitem(PRESETS, "pendulum-g", {})
    register_family("pendulum-g", GymTaskFamily.factory(env_id="Pendulum-v1", tasks=[{"g": g} for g in GS]),
                    replace=True)  # fmt: skip
    fam = registry.make_family("pendulum-g")
    assert "reward_fn" not in fam.capabilities
    with pytest.raises(NotImplementedError, match="cannot be relabelled"):
        fam.reward(np.zeros((1, 1)), np.zeros((1, 3)), np.zeros((1, 1)), np.zeros((1, 3)))
    relabelling = [a.name for a in ALGORITHMS.values() if a.strategy.relabels]
    assert {"htr-ser", "htr-ec"} <= set(relabelling)
    for algo in relabelling:
        with pytest.raises(ConfigError, match=r"does not provide: .*reward_fn \("):
            validate(make_config("pendulum-g", algo=algo))
    validate(make_config("pendulum-g", algo="pearl"))  # relabels nothing: accepted
    with_reward = GymTaskFamily.factory(env_id="Pendulum-v1", tasks=[{"g": 9.8}], reward_fn=pendulum_reward)
    register_family("pendulum-g", with_reward, replace=True)
    with pytest.raises(ConfigError) as e:
        validate(make_config("pendulum-g", algo="htr-ser"))
    assert "hindsight_goal" in str(e.value) and "reward_fn" not in str(e.value)


@pytest.mark.parametrize("source", ["list", "callback"])
def test_pearl_trains_on_a_gymnasium_family_through_the_cli(source, monkeypatch, tmp_path):
    monkeypatch.setattr(registry, "FAMILIES", dict(registry.FAMILIES))
    monkeypatch.setitem(PRESETS, "pendulum-g", {})
    if source == "list":
        ctor = GymTaskFamily.factory(env_id="Pendulum-v1", tasks=[{"g": g} for g in GS], horizon=20)
    else:
        ctor = GymTaskFamily.factory(
            env_id="Pendulum-v1", task_fn=lambda rng, n: [{"g": g} for g in rng.uniform(2, 12, n)], horizon=20
        )
    register_family("pendulum-g", ctor, replace=True)
    args = [f"{k}={v}" for k, v in TINY.items()]
    run = tmp_path / "run"
    assert main(["train", "--family", "pendulum-g", "--algo", "pearl", "--run-dir", str(run), *args, "--quiet"]) == 0
    cols = read_progress(run / "progress.csv")
    assert len(cols["Iteration"]) == 2 and np.isfinite(cols["AverageReturn_all_test_tasks"]).all()
    cfg = apply_overrides(make_config("pendulum-g"), TINY)
    tasks = registry.make_family("pendulum-g").sample_tasks(np.random.default_rng(cfg.seed), 4, 2)
    assert ((tasks.train >= 2) & (tasks.train <= 12)).all()


def test_library_gymnasium_ids_resolve_in_a_fresh_process_without_importing_the_package_first():
    """Gymnasium 1.x has no plugin entry points (removed in 1.0); its ``module:id`` form imports the module that
    registers the id, so ``gymnasium.make`` alone works in a process that never imported metarelabel."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import sys, gymnasium as gym\n"
        "assert 'metarelabel' not in sys.modules\n"
        "env = gym.make('metarelabel:metarelabel/SparsePointRobot-v0')\n"
        "obs, info = env.reset(seed=0)\n"
        "obs, r, term, trunc, info = env.step(env.action_space.sample())\n"
        "print(env.spec.id, env.spec.max_episode_steps, type(env.unwrapped).__name__, 0.0 <= r <= 1.0)\n"
    )
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = {**os.environ, "PYTHONPATH": src}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd="/")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["metarelabel/SparsePointRobot-v0", "20", "FamilyEnv", "True"]


def test_an_episode_the_env_ends_stays_ended_although_the_vector_env_autoresets_it():
    """InvertedPendulum falls within a few full-force steps; Gymnasium's vector env then resets that sub-env on
    the next step. The batched episode must stay terminated, keep its last observation and earn nothing."""
    fam = GymTaskFamily(env_id="InvertedPendulum-v5", tasks=[{"reset_noise_scale": 0.01}, {"reset_noise_scale": 0.1}])
    assert fam.capabilities == frozenset() and (fam.action_low[0], fam.action_high[0]) == (-3.0, 3.0)
    env = fam.make_env(2)
    env.reset(fam.tasks, np.random.default_rng(0))
    ended_at: dict[int, int] = {}
    last: dict[int, np.ndarray] = {}
    for t in range(12):
        res = env.step(np.array([[1.0], [-1.0]], np.float32))
        for i in range(2):
            if i in ended_at:
                assert res.terminated[i] and not res.truncated[i] and res.rewards["dense"][i] == 0.0
                np.testing.assert_array_equal(res.next_obs[i], last[i])
            elif res.terminated[i]:
                ended_at[i], last[i] = t, res.next_obs[i].copy()
    assert sorted(ended_at) == [0, 1] and max(ended_at.values()) < 11  # both fell, and were stepped after it
