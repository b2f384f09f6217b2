"""The task-family contract, checked on every family of the registry (a newly registered family is covered as is).

Splits (seeded, shapes, disjoint; also every non-default split of :data:`SPLIT_VARIANTS`), the batched env (shapes,
dtypes, truncation), ``step`` rewards equal to the pure ``reward`` for every kind, success and termination equal to the
env's, the episode success (``[n]`` bool, False without a valid step, True when every step succeeds, False when none
does, monotone in the step flags, blind to padded steps), the declared capabilities being true (a hindsight task is
solved by its transition wherever some task is, by every transition outside :data:`MIN_SPEED_HINDSIGHT`, and no other
task scores higher on it; the undeclared ones raise ``NotImplementedError``), repr and pickling, reward-kind checks,
exact save/restore where an env offers it, and the Gymnasium wrapper. The example of ``docs/envs.md`` ("Adding a
family") passes the same checks.

Family-specific behaviour (hand-computed rewards, dynamics, presets) is tested in ``tests/test_envs*.py``.
"""

from __future__ import annotations

import ast
import functools
import importlib.util
import inspect
import pickle
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from metarelabel.envs import CAPABILITIES, REWARD_KINDS, FamilyEnv, TaskFamily, make_family, registry
from metarelabel.envs.mixins import RandParamsMixin
from metarelabel.envs.mujoco_base import MujocoFamily
from metarelabel.envs.registry import FAMILIES, GYM_ENVS, family_names

NAMES = family_names()
SHARED_TRAIN_TEST = frozenset({"cheetah-dir", "ant-dir"})
"""Families whose test tasks are their train tasks (oyster's two-task setting); every other split is disjoint."""
FIXED_TASK_SETS = SHARED_TRAIN_TEST | {"cheetah-negated-joints", "ant-negated-joints"}
"""Families whose default split is a fixed task set (the seed picks subsets only); every other split is seeded."""
MIN_SPEED_HINDSIGHT = frozenset({"cheetah-dir", "ant-dir", "humanoid-dir"})
"""Families (by class ``name``) whose step success needs a minimum speed: a slower transition solves no task, so its
hindsight task (the direction it moved in) is a success only where it solves some task; in every other family the
hindsight task is a success of every transition. ``tests/test_success.py`` checks fast and slow transitions."""
SPLIT_VARIANTS: dict[str, tuple[str, dict[str, str]]] = {
    "cheetah-vel[mier]": ("cheetah-vel", {"split": "mier"}),
    "cheetah-vel[medium]": ("cheetah-vel", {"split": "medium"}),
    "cheetah-vel[hard]": ("cheetah-vel", {"split": "hard"}),
    "ant-dir[mier-ood]": ("ant-dir", {"split": "mier-ood"}),
    "walker2d-params[mier-ood]": ("walker2d-params", {"split": "mier-ood"}),
}
"""Label -> (family, ``env.params``) of the non-default (out-of-distribution) splits: held out, seeded, sized."""
SHIFTED_TEST_PARAMS = frozenset({"walker2d-params[mier-ood]"})
"""Splits whose test exponents lie beyond ``log_scale_limit`` by design (MIER's OOD dynamics); their train tasks
keep the family's ``U(-L, L)``."""
N_ENVS, STEPS = 3, 25
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "custom_family.py"
# Warnings check_env emits for any Box(-inf, inf) observation space or for a wrapped env; not errors.
_BENIGN = ("infinity", "different from the unwrapped", "alternative render modes")


@dataclass(frozen=True)
class Rollout:
    """``STEPS`` random steps of ``N_ENVS`` episodes: per-step inputs and results, and the flattened live steps."""

    tasks: np.ndarray
    first_obs: np.ndarray
    steps: list  # (obs, clipped action, StepResult)
    current_observation: np.ndarray | None


def make_rollout(fam: TaskFamily, seed: int = 0) -> Rollout:
    rng = np.random.default_rng(seed)
    train = fam.sample_tasks(rng).train
    tasks = train[rng.integers(len(train), size=N_ENVS)]
    env = fam.make_env(N_ENVS)
    obs = env.reset(tasks, rng)
    first = obs
    steps = []
    for _ in range(min(STEPS, fam.horizon)):
        a = rng.uniform(-1.2, 1.2, size=(N_ENVS, fam.action_dim)).astype(np.float32)  # beyond [-1, 1]: clipped
        res = env.step(a)
        steps.append((obs, np.clip(a, -1.0, 1.0), res))
        obs = res.next_obs
    current = env.current_observation() if hasattr(env, "current_observation") else None
    return Rollout(tasks=tasks, first_obs=first, steps=steps, current_observation=current)


@functools.cache
def rollout(name: str) -> Rollout:
    return make_rollout(make_family(name))


def live_transitions(r: Rollout) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(tasks, obs, action, next_obs)`` of every step taken before its episode terminated (what is collected)."""
    done = np.zeros(N_ENVS, dtype=bool)
    out = []
    for obs, a, res in r.steps:
        live = ~done
        out.append((r.tasks[live], obs[live], a[live], res.next_obs[live]))
        done = done | res.terminated
    return tuple(np.concatenate(x) for x in zip(*out, strict=True))  # type: ignore[return-value]


# ------------------------------------------------------------------------------------------------ the checks


def check_split(fam: TaskFamily, name: str) -> None:
    a, b = fam.sample_tasks(np.random.default_rng(7)), fam.sample_tasks(np.random.default_rng(7))
    np.testing.assert_array_equal(a.train, b.train)
    np.testing.assert_array_equal(a.test, b.test)
    assert a.train.shape == (fam.default_n_train, fam.task_dim)
    assert a.test.shape == (fam.default_n_test, fam.task_dim)
    assert a.train.dtype == np.float64 and a.test.dtype == np.float64
    assert np.isfinite(a.train).all() and np.isfinite(a.test).all()
    train_rows, test_rows = {r.tobytes() for r in a.train}, {r.tobytes() for r in a.test}
    assert len(train_rows) == len(a.train) and len(test_rows) == len(a.test)  # no duplicates
    if name in SHARED_TRAIN_TEST:
        np.testing.assert_array_equal(a.train, a.test)
    else:
        assert not train_rows & test_rows, "test tasks must be held out"
        small = fam.sample_tasks(np.random.default_rng(7), n_train=3, n_test=2)
        assert small.train.shape == (3, fam.task_dim) and small.test.shape == (2, fam.task_dim)
    if name not in FIXED_TASK_SETS:
        assert not np.array_equal(a.train, fam.sample_tasks(np.random.default_rng(8)).train)
    if isinstance(fam, RandParamsMixin):
        u_train, u_test = a.train[:, fam.param_offset :], a.test[:, fam.param_offset :]
        assert u_train.shape[1] == u_test.shape[1] == fam.n_params
        u = u_train if name in SHIFTED_TEST_PARAMS else np.concatenate([u_train, u_test])
        assert np.abs(u).max() <= fam.log_scale_limit and np.abs(u).max() > 0.8 * fam.log_scale_limit
        if name in SHIFTED_TEST_PARAMS:  # every test task lies, on average over its elements, beyond the train range
            assert (u_test.mean(axis=1) > fam.log_scale_limit).all()


def check_env_and_rewards(fam: TaskFamily, r: Rollout) -> None:
    n = N_ENVS
    assert r.first_obs.dtype == np.float32 and r.first_obs.shape == (n, fam.obs_dim)
    assert np.isfinite(r.first_obs).all()
    for t, (obs, a, res) in enumerate(r.steps):
        assert res.next_obs.dtype == np.float32 and res.next_obs.shape == (n, fam.obs_dim)
        assert set(res.rewards) == set(fam.reward_kinds)
        for kind in fam.reward_kinds:
            pure = fam.reward(r.tasks, obs, a, res.next_obs, kind)
            assert res.rewards[kind].dtype == np.float32 and res.rewards[kind].shape == (n,)
            assert pure.dtype == np.float32
            np.testing.assert_array_equal(res.rewards[kind], pure)  # bit for bit: relabeling reproduces the env
        for flags in (res.terminated, res.truncated, res.success):
            assert flags.dtype == bool and flags.shape == (n,)
        np.testing.assert_array_equal(res.success, fam.success(r.tasks, obs, a, res.next_obs))
        np.testing.assert_array_equal(res.truncated, np.full(n, t + 1 == fam.horizon))
    if r.current_observation is not None:  # the stored observation is the one the simulator state gives
        np.testing.assert_array_equal(r.current_observation, r.steps[-1][2].next_obs)
    # pure functions broadcast: every transition under every task at once (what relabeling does)
    _, o, a, nxt = (np.concatenate(x) for x in zip(*((r.tasks, *s[:2], s[2].next_obs) for s in r.steps), strict=True))
    for kind in fam.reward_kinds:
        all_r = fam.reward(r.tasks[:, None], o[None], a[None], nxt[None], kind)
        assert all_r.shape == (n, len(o)) and all_r.dtype == np.float32
        np.testing.assert_array_equal(all_r[1], fam.reward(r.tasks[1], o, a, nxt, kind))
    all_s = fam.success(r.tasks[:, None], o[None], a[None], nxt[None])
    assert all_s.shape == (n, len(o)) and all_s.dtype == bool
    np.testing.assert_array_equal(all_s[1], fam.success(r.tasks[1], o, a, nxt))


def check_reward_kinds(fam: TaskFamily, r: Rollout) -> None:
    assert fam.reward_kinds and set(fam.reward_kinds) <= set(REWARD_KINDS)
    for kind in fam.reward_kinds:
        fam.check_reward_kind(kind)
    with pytest.raises(ValueError, match=", ".join(fam.reward_kinds)):
        fam.check_reward_kind("no-such-kind")
    obs, a, res = r.steps[0]
    with pytest.raises(ValueError, match="no-such-kind"):
        fam.reward(r.tasks, obs, a, res.next_obs, "no-such-kind")


def check_capabilities(fam: TaskFamily, r: Rollout) -> None:
    caps = type(fam).capabilities
    assert isinstance(caps, frozenset) and "reward_fn" in caps and caps <= set(CAPABILITIES)
    tasks, obs, a, nxt = live_transitions(r)
    # hindsight_task: the achieved task is solved by its transition
    if "hindsight_task" in caps:
        hind = fam.hindsight_task(obs, a, nxt)
        assert hind.shape == (len(obs), fam.task_dim) and hind.dtype == np.float64
        hit = fam.success(hind, obs, a, nxt)
        others = fam.sample_tasks(np.random.default_rng(1)).train[:5]
        by_others = fam.success(others[:, None], obs[None], a[None], nxt[None]).any(0)
        solves_some = fam.success(tasks, obs, a, nxt) | by_others
        assert (hit | ~solves_some).all(), "a transition solves some task but not its hindsight task"
        if type(fam).name not in MIN_SPEED_HINDSIGHT:
            assert hit.all()
        # and it is the best task for its transition: no other task scores higher, under any reward kind
        for kind in fam.reward_kinds:
            best = fam.reward(hind, obs, a, nxt, kind)
            rest = fam.reward(others[:, None], obs[None], a[None], nxt[None], kind)
            assert (best[None] >= rest).all(), f"a task scores higher than the hindsight task ({kind})"
    else:
        with pytest.raises(NotImplementedError):
            fam.hindsight_task(obs, a, nxt)
    # hindsight_goal: implied by hindsight_task (then it is that task); otherwise the goal moves to what the transition
    # reached, the rest of its own task stays, and no task of the same dynamics scores higher on it
    if "hindsight_task" in caps:
        assert "hindsight_goal" in caps
    if "hindsight_goal" in caps:
        goal = fam.hindsight_goal(tasks, obs, a, nxt)
        assert goal.shape == (len(obs), fam.task_dim) and goal.dtype == np.float64
        if "hindsight_task" in caps:
            np.testing.assert_array_equal(goal, fam.hindsight_task(obs, a, nxt))
        else:
            k = fam.goal_dim
            np.testing.assert_array_equal(goal[:, k:], tasks[:, k:])
            assert fam.success(goal, obs, a, nxt).all()
            others = fam.sample_tasks(np.random.default_rng(1)).train[:5]
            same_dynamics = np.concatenate(
                [
                    np.broadcast_to(others[:, None, :k], (len(others), len(obs), k)),
                    np.broadcast_to(tasks[None, :, k:], (len(others), *tasks[:, k:].shape)),
                ],
                axis=-1,
            )
            for kind in fam.reward_kinds:
                best = fam.reward(goal, obs, a, nxt, kind)
                rest = fam.reward(same_dynamics, obs[None], a[None], nxt[None], kind)
                assert (best[None] >= rest).all(), f"a goal scores higher than the hindsight goal ({kind})"
    else:
        with pytest.raises(NotImplementedError):
            fam.hindsight_goal(tasks, obs, a, nxt)
    # termination_fn: the pure function is the env's own termination, step by step
    if "termination_fn" in caps:
        for o, act, res in r.steps:
            term = fam.terminated(r.tasks, o, act, res.next_obs)
            assert term.dtype == bool and term.shape == (N_ENVS,)
            np.testing.assert_array_equal(term, res.terminated)
        all_t = fam.terminated(r.tasks[:, None], obs[None], a[None], nxt[None])
        assert all_t.shape == (N_ENVS, len(obs)) and all_t.dtype == bool
    else:
        with pytest.raises(NotImplementedError, match="no pure termination function"):
            fam.terminated(tasks, obs, a, nxt)


def check_episode_success(fam: TaskFamily, r: Rollout) -> None:
    """``episode_success`` on hand-made flags (the horizon's length, and empty) and on the rollout's own flags."""
    n, length = 4, fam.horizon

    def episode(success: np.ndarray, valid: np.ndarray) -> np.ndarray:
        out = fam.episode_success(success, valid)
        assert isinstance(out, np.ndarray) and out.dtype == bool and out.shape == (len(success),)
        return out

    yes, no = np.ones((n, length), bool), np.zeros((n, length), bool)
    assert not episode(yes, no).any(), "an episode without a valid step cannot succeed"
    assert not episode(no[:, :0], no[:, :0]).any(), "an empty episode cannot succeed"
    assert episode(yes, yes).all(), "an episode whose every step succeeded must succeed"
    assert not episode(no, yes).any(), "an episode without a successful step cannot succeed"
    rng = np.random.default_rng(0)
    lengths = rng.integers(0, length + 1, size=64)
    valid = np.arange(length)[None] < lengths[:, None]
    for p in (0.1, 0.5, 0.9, 0.99):
        flags = rng.random((64, length)) < p
        base = episode(flags & valid, valid)
        np.testing.assert_array_equal(episode(flags, valid), base)  # flags on padded steps are ignored
        more = (flags | (rng.random((64, length)) < 0.3)) & valid
        assert (episode(more, valid) >= base).all(), "more successful steps turned a success into a failure"
    # the rollout's own flags, with the collector's prefix mask
    succ = np.stack([res.success for _, _, res in r.steps], axis=1)
    term = np.stack([res.terminated for _, _, res in r.steps], axis=1)
    live = np.cumsum(np.concatenate([np.zeros((N_ENVS, 1), bool), term[:, :-1]], axis=1), axis=1) == 0
    episode(succ & live, live)


def check_repr_and_pickle(fam: TaskFamily) -> None:
    text = repr(fam)
    assert text.startswith(f"{type(fam).__name__}(") and text.endswith(")")
    params = inspect.signature(type(fam).__init__).parameters.values()
    for p in params:
        if p.name != "self" and p.kind is p.KEYWORD_ONLY:
            assert f"{p.name}=" in text, f"constructor argument {p.name} missing from {text}"
    clone = pickle.loads(pickle.dumps(fam))
    assert type(clone) is type(fam) and repr(clone) == text


def check_state_restore(fam: TaskFamily) -> None:
    """Where the env offers ``get_state``/``set_state``: stepping after a restore is bit-identical."""
    env = fam.make_env(2)
    if not (hasattr(env, "get_state") and hasattr(env, "set_state")):
        return
    rng = np.random.default_rng(3)
    env.reset(fam.sample_tasks(rng).train[:2], rng)
    obs = None
    for _ in range(min(4, fam.horizon - 6)):
        obs = env.step(rng.uniform(-1, 1, (2, fam.action_dim)).astype(np.float32)).next_obs
    state = env.get_state()
    actions = rng.uniform(-1, 1, (6, 2, fam.action_dim)).astype(np.float32)
    first = [env.step(a) for a in actions]
    for target in (env, fam.make_env(2)):  # into the same env and into a fresh one
        restored = target.set_state(state)
        if obs is not None:
            np.testing.assert_array_equal(restored, obs)
        if hasattr(target, "current_observation"):  # the restored simulator state gives the stored observation
            np.testing.assert_array_equal(target.current_observation(), restored)
        for a, ref in zip(actions, first, strict=True):
            res = target.step(a)
            np.testing.assert_array_equal(res.next_obs, ref.next_obs)
            for kind in fam.reward_kinds:
                np.testing.assert_array_equal(res.rewards[kind], ref.rewards[kind])
            np.testing.assert_array_equal(res.terminated, ref.terminated)
            np.testing.assert_array_equal(res.success, ref.success)
        if hasattr(target, "t"):
            assert target.t == env.t


def check_gymnasium(fam: TaskFamily) -> None:
    env = FamilyEnv(fam, reward_kind=fam.reward_kinds[-1])
    _check_env_clean(env)
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space and info["task"].shape == (fam.task_dim,)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs in env.observation_space and isinstance(reward, float)
    assert reward == info[f"reward_{fam.reward_kinds[-1]}"]
    assert {f"reward_{k}" for k in fam.reward_kinds} | {"success", "task"} <= set(info)


def _check_env_clean(env: gym.Env) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    bad = [str(w.message) for w in caught if not any(b in str(w.message) for b in _BENIGN)]
    assert not bad, bad


def check_family(fam: TaskFamily, name: str, r: Rollout) -> None:
    """Every check of this file, on one family (for families registered at run time)."""
    assert isinstance(fam, TaskFamily)
    check_split(fam, name)
    check_env_and_rewards(fam, r)
    check_reward_kinds(fam, r)
    check_capabilities(fam, r)
    check_episode_success(fam, r)
    check_repr_and_pickle(fam)
    check_state_restore(fam)
    check_gymnasium(fam)


# ------------------------------------------------------------------------------------------------ the tests


@pytest.mark.parametrize("name", NAMES)
def test_split(name: str) -> None:
    check_split(make_family(name), name)


@pytest.mark.parametrize("label", sorted(SPLIT_VARIANTS))
def test_split_variant(label: str) -> None:
    """Each non-default split passes the split contract, names itself in ``repr`` and survives pickling."""
    name, params = SPLIT_VARIANTS[label]
    fam = make_family(name, **params)
    default = make_family(name).sample_tasks(np.random.default_rng(7)).test
    assert not np.array_equal(fam.sample_tasks(np.random.default_rng(7)).test, default)  # a different split
    check_split(fam, label)
    check_repr_and_pickle(fam)
    assert f"split={params['split']!r}" in repr(fam)
    with pytest.raises(ValueError, match="unknown split"):
        make_family(name, split="no-such-split")


@pytest.mark.parametrize("name", NAMES)
def test_env_shapes_and_step_rewards_equal_pure_rewards(name: str) -> None:
    check_env_and_rewards(make_family(name), rollout(name))


@pytest.mark.parametrize("name", NAMES)
def test_reward_kinds_are_checked(name: str) -> None:
    check_reward_kinds(make_family(name), rollout(name))


@pytest.mark.parametrize("name", NAMES)
def test_declared_capabilities_are_true(name: str) -> None:
    check_capabilities(make_family(name), rollout(name))


@pytest.mark.parametrize("name", NAMES)
def test_episode_success_is_consistent_with_step_success(name: str) -> None:
    check_episode_success(make_family(name), rollout(name))


@pytest.mark.parametrize("name", NAMES)
def test_repr_and_pickle(name: str) -> None:
    check_repr_and_pickle(make_family(name))


@pytest.mark.parametrize("name", NAMES)
def test_state_save_restore_is_exact(name: str) -> None:
    check_state_restore(make_family(name))


@pytest.mark.parametrize("name", NAMES)
def test_family_env_passes_gymnasium_checks(name: str) -> None:
    check_gymnasium(make_family(name))


@pytest.mark.parametrize("name", [n for n in NAMES if isinstance(make_family(n), MujocoFamily)])
def test_mujoco_model_matches_declared_constants(name: str) -> None:
    fam = make_family(name)
    assert isinstance(fam, MujocoFamily)
    model = fam.base_model()  # checks the timestep and the actuator count itself
    assert model.nu == fam.action_dim and model.opt.timestep == pytest.approx(fam.timestep)


@pytest.mark.parametrize("env_id", sorted(GYM_ENVS))
def test_registered_gymnasium_id(env_id: str) -> None:
    family, kind = GYM_ENVS[env_id]
    assert family in FAMILIES and kind in make_family(family).reward_kinds
    env = gym.make(env_id)
    assert env.spec is not None and env.spec.max_episode_steps == make_family(family).horizon
    assert env.unwrapped.reward_kind == kind
    _check_env_clean(env.unwrapped)
    env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs.shape == env.observation_space.shape and reward == info[f"reward_{kind}"]
    env.close()


def test_capability_names() -> None:
    assert set(CAPABILITIES) == {"hindsight_task", "hindsight_goal", "termination_fn", "reward_fn"}
    assert TaskFamily.capabilities == frozenset({"reward_fn"})


def test_registry_names() -> None:
    assert NAMES == sorted(FAMILIES)
    with pytest.raises(ValueError, match="already registered"):
        registry.register_family(NAMES[0], FAMILIES[NAMES[0]])
    with pytest.raises(ValueError, match="non-empty"):
        registry.register_family("", FAMILIES[NAMES[0]])


def test_example_family_passes_the_contract(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setattr(registry, "FAMILIES", dict(registry.FAMILIES))  # the example's registration stays here
    spec = importlib.util.spec_from_file_location("custom_family_example", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # a real module, so that its family pickles
    spec.loader.exec_module(module)
    module.main()  # what `python examples/custom_family.py` runs
    assert "success True" in capsys.readouterr().out
    name = module.LineGoal.name
    assert name in registry.family_names() and name not in FAMILIES
    fam = make_family(name)
    assert isinstance(fam, module.LineGoal)
    check_family(fam, name, make_rollout(fam))


def test_envs_layout_rules() -> None:
    """No family module imports a sibling family module; no module imports another module's private names."""
    envs = Path(registry.__file__).parent
    family_modules = {f.__module__ for f in FAMILIES.values()}
    assert "metarelabel.envs.registry" not in family_modules
    for path in sorted(envs.glob("*.py")):
        module = f"metarelabel.envs.{path.stem}"
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ImportFrom) or not (node.module or "").startswith("metarelabel.envs"):
                continue
            private = [a.name for a in node.names if a.name.startswith("_")]
            assert not private, f"{path.name} imports private names {private} from {node.module}"
            if module in family_modules and module != "metarelabel.envs.registry":
                assert node.module not in family_modules, f"family module {path.name} imports {node.module}"
