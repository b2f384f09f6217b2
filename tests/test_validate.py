"""The whole-config validation (``config/validate.py``): each check at its bounds, with the message it gives."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from metarelabel import make_config
from metarelabel.config import validate as V
from metarelabel.config.schema import ConfigError
from metarelabel.config.validate import MAX_INT, MAX_SEED, memory_lower_bound, validate


def base(family: str = "point-robot", algo: str | None = None):
    return make_config(family, preset="fast", **({"algo": algo} if algo else {}))


def section(cfg, name: str, **changes):
    return replace(cfg, **{name: replace(getattr(cfg, name), **changes)})


def refused(cfg, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        validate(cfg)


def test_a_valid_config_comes_back_unchanged():
    cfg = base()
    assert validate(cfg) is cfg


@pytest.mark.parametrize(
    "name", ["num_iterations", "num_tasks_sample", "num_train_steps_per_itr", "meta_batch", "batch_size",
             "embedding_batch_size", "replay_buffer_size"],
)  # fmt: skip
def test_collect_sizes_must_be_positive(name):
    small = {"embedding_batch_size": 1} if name == "replay_buffer_size" else {}  # a context must fit the buffer
    validate(section(base(), "collect", **{name: 1, **small}))
    refused(section(base(), "collect", **{name: 0}), rf"^collect\.{name}: must be > 0, got 0$")


@pytest.mark.parametrize("name", ["num_initial_steps", "num_steps_prior", "num_steps_posterior",
                                  "num_extra_rl_steps_posterior"])  # fmt: skip
def test_collect_steps_may_be_zero_not_negative(name):
    validate(section(base(), "collect", **{name: 0}))
    refused(section(base(), "collect", **{name: -1}), rf"^collect\.{name}: must be >= 0, got -1$")


def test_some_collection_must_fill_the_encoder_buffer():
    empty = {"num_initial_steps": 0, "num_steps_prior": 0, "num_steps_posterior": 0}
    refused(section(base(), "collect", **empty), "all 0; the encoder buffer would stay empty")
    for name in empty:  # any one of them is enough
        validate(section(base(), "collect", **{**empty, name: 1}))


@pytest.mark.parametrize("name", ["every", "num_evals", "num_steps_per_eval", "n_train_tasks"])
def test_eval_sizes(name):
    validate(section(base(), "eval", **{name: 1}))
    refused(section(base(), "eval", **{name: 0}), rf"^eval\.{name}: must be > 0, got 0$")


def test_eval_exploration_trajectories_and_the_other_counts():
    validate(section(base(), "eval", num_exp_traj_eval=0))
    refused(section(base(), "eval", num_exp_traj_eval=-1), r"^eval\.num_exp_traj_eval: must be >= 0")
    for key in ("n_train_tasks", "n_test_tasks"):
        refused(section(base(), "env", **{key: 0}), rf"^env\.{key}: must be > 0, got 0$")
    refused(replace(base(), num_threads=0), r"^num_threads: must be > 0")
    refused(replace(base(), checkpoint_every=0), r"^checkpoint_every: must be > 0")


def test_device_names():
    for ok in ("auto", "cpu", "cuda", "cuda:1"):
        validate(replace(base(), device=ok))
    for bad in ("gpu", "CUDA", "cud:0", "tpu"):
        refused(replace(base(), device=bad), rf"^device: '{bad}' is not allowed; allowed: auto, cpu, cuda, cuda:N$")


def test_context_batch_must_fit_a_tasks_buffer():
    cfg = section(base(), "collect", embedding_batch_size=100, replay_buffer_size=100)
    validate(cfg)
    refused(section(cfg, "collect", embedding_batch_size=101),
            r"^collect\.embedding_batch_size \(101\) exceeds .* \(collect\.replay_buffer_size = 100\)$")  # fmt: skip


def test_tasks_sampled_per_iteration_must_exist():
    cfg = section(base(), "env", n_train_tasks=7)
    validate(section(cfg, "collect", num_tasks_sample=7))
    refused(section(cfg, "collect", num_tasks_sample=8),
            r"^collect\.num_tasks_sample \(8\) exceeds env\.n_train_tasks \(7\)$")  # fmt: skip
    # no task count set: the family's own count applies later, no bound here
    validate(section(section(base(), "env", n_train_tasks=None), "collect", num_tasks_sample=MAX_INT))


def test_names_must_be_non_empty_strings():
    for key, cfg in (
        ("algo", replace(base(), algo=" ")),
        ("env.family", section(base(), "env", family="")),
        ("device", replace(base(), device="")),
        ("device", replace(base(), device=None)),
    ):
        refused(cfg, rf"^{key}: must be a non-empty name, got ")


def test_unknown_family_and_bad_family_parameters():
    refused(section(base(), "env", family="point-robbot"), "unknown family 'point-robbot' .*did you mean 'point-robot'")
    refused(section(base(), "env", params={"no_such_param": 1}), r"^env\.params: ")


def test_numbers_are_finite_and_bounded_in_every_section():
    refused(section(base(), "agent", qf_lr=math.inf), r"^agent\.qf_lr: must be a finite number, got inf$")
    refused(section(base(), "agent", qf_lr=math.nan), r"^agent\.qf_lr: must be a finite number, got nan$")
    validate(section(base(), "collect", replay_buffer_size=MAX_INT))
    refused(section(base(), "collect", replay_buffer_size=MAX_INT + 1),
            rf"^collect\.replay_buffer_size: {MAX_INT + 1} is too large \(at most {MAX_INT}\)$")  # fmt: skip
    refused(section(base(), "collect", num_steps_prior=-MAX_INT - 1), r"^collect\.num_steps_prior: -2147483648 is too")
    # tuple entries are named by their index
    refused(section(base(), "agent", encoder_hidden=(64, MAX_INT + 1)), r"^agent\.encoder_hidden\[1\]: .* too large")
    # the seed has its own range
    for ok in (0, MAX_SEED):
        validate(replace(base(), seed=ok))
    for bad in (-1, MAX_SEED + 1):
        refused(replace(base(), seed=bad), rf"^seed: must be an integer in \[0, 2\*\*63 - 1\], got {bad}$")
    # booleans are not sizes
    validate(section(base(), "agent", use_next_obs_in_context=True))


def test_leaves_walk_nested_sections_and_tuples():
    cfg = base()
    leaves = dict(V._leaves(cfg))
    assert leaves["collect.meta_batch"] == cfg.collect.meta_batch
    assert leaves["agent.encoder_hidden[0]"] == cfg.agent.encoder_hidden[0]
    assert leaves["agent.encoder_hidden[1]"] == cfg.agent.encoder_hidden[1]
    assert leaves["seed"] == cfg.seed and "env.family" in leaves and "collect" not in leaves
    assert leaves["agent.latent_dim"] == cfg.agent.latent_dim  # the fields before a tuple are kept


def test_algorithm_alias_and_section_types(monkeypatch):
    cfg = base()
    ser = base(algo="htr-ser")
    refused(replace(ser, relabel=cfg.relabel),
            r"^relabel: htr-ser takes a \w+ section, got \w+ \(build configs with make_config")  # fmt: skip
    refused(replace(cfg, agent=base(algo="mql").agent), r"^agent: pearl takes a AgentConfig section, got MQLConfig ")
    refused(replace(cfg, algo="pearll"), "unknown algo 'pearll'")
    # a name that resolves to another algorithm (an alias, as a plugin may register) must be stored as that name
    real = V.get_algorithm
    monkeypatch.setattr(V, "get_algorithm", lambda name: real("pearl" if name == "my-pearl" else name))
    refused(replace(cfg, algo="my-pearl"), r"^algo: 'my-pearl' is an alias; the config must hold the name 'pearl'$")


def test_a_sections_own_check_is_prefixed_with_the_section():
    refused(section(base(algo="htr-ser"), "relabel", k=1.5), r"^relabel\.k: ")
    refused(section(base(), "agent", kl_lambda=-1.0), r"^agent\.kl_lambda: ")


def test_the_family_must_offer_what_the_algorithm_needs():
    cfg = base("hopper-params", algo="htr-ser")
    refused(cfg, r"^algo htr-ser needs what family hopper-params does not provide: hindsight_goal \(")
    refused(
        base("hopper-params", algo="htr-ec"), r"^algo htr-ec needs .* hopper-params does not provide: hindsight_task \("
    )
    # a goal-and-dynamics family names a hindsight goal (SER) but no hindsight task (EC clusters whole tasks)
    validate(base("point-robot-params", algo="htr-ser"))
    refused(base("point-robot-params", algo="htr-ec"), r"^algo htr-ec needs .*: hindsight_task \(")


@pytest.mark.parametrize("consumer", ["rl", "context", "eval"])
def test_reward_kinds_must_be_the_familys(consumer):
    cfg = base("hopper-params")
    refused(section(cfg, "reward", **{consumer: "sparse"}),
            rf"^reward\.{consumer}='sparse': hopper-params has dense reward$")  # fmt: skip


def test_memory_lower_bound_by_hand():
    cfg = base()
    a, c, e = cfg.agent, cfg.collect, cfg.eval
    w, n, h = a.net_size, a.n_layers, list(a.encoder_hidden)
    weights = 5 * (n - 1) * w * w + sum(x * y for x, y in zip(h, h[1:], strict=False))
    acts = c.meta_batch * c.batch_size * (5 * n * w + sum(h))
    tasks = cfg.env.n_test_tasks + (e.n_train_tasks or cfg.env.n_test_tasks)
    assert memory_lower_bound(cfg) == 4 * (3 * weights + acts + tasks * e.num_evals * e.num_steps_per_eval * 3)
    big = section(cfg, "agent", net_size=2 * w)
    assert memory_lower_bound(big) > memory_lower_bound(cfg)
    # no test-task count: one task stands in
    none = section(section(cfg, "env", n_test_tasks=None), "eval", n_train_tasks=None)
    assert memory_lower_bound(none) == 4 * (3 * weights + acts + 2 * e.num_evals * e.num_steps_per_eval * 3)


def test_an_obvious_memory_excess_is_refused_naming_both_sizes(monkeypatch):
    cfg = base()
    need = memory_lower_bound(cfg)
    monkeypatch.setattr(V, "_physical_memory", lambda: need)
    validate(cfg)
    monkeypatch.setattr(V, "_physical_memory", lambda: need - 1)
    gib = f"{need / 2**30:.1f}"
    refused(cfg, rf"^agent/collect sizes need at least {gib} GiB of memory .*; this machine has {gib} GiB$")
    monkeypatch.setattr(V, "_physical_memory", lambda: None)  # unknown: not checked
    validate(cfg)


def test_physical_memory_is_this_machines():
    total = V._physical_memory()
    assert total is not None and total > 2**28  # a POSIX machine with at least 256 MiB


def test_the_encoder_buffer_check_adds_the_three_phases():
    empty = {"num_initial_steps": 0, "num_steps_prior": 0, "num_steps_posterior": 0}
    for pair in (("num_steps_prior", "num_steps_posterior"), ("num_initial_steps", "num_steps_prior")):
        validate(section(base(), "collect", **{**empty, **dict.fromkeys(pair, 1)}))


def test_wandb_needs_its_package(monkeypatch):
    real = V.importlib.util.find_spec

    def find_spec(installed: bool):
        return lambda name: (object() if installed else None) if name == "wandb" else real(name)

    for installed in (False, True):
        monkeypatch.setattr(V.importlib.util, "find_spec", find_spec(installed))
        validate(replace(base(), wandb=False))
        if installed:
            validate(replace(base(), wandb=True))
        else:
            refused(replace(base(), wandb=True),
                    r"^wandb=true needs the wandb package: pip install 'metarelabel\[wandb\]'$")  # fmt: skip


def test_every_missing_capability_and_every_reward_kind_is_named(monkeypatch):
    family = V._check_family(base())
    bare = type("Bare", (), {"capabilities": frozenset(), "reward_kinds": family.reward_kinds})()
    monkeypatch.setattr(V, "_check_family", lambda cfg: bare)
    both = r"^algo htr-ser needs what family point-robot does not provide: hindsight_goal \(.*\); reward_fn \("
    refused(base(algo="htr-ser"), both)
    monkeypatch.undo()
    refused(section(base(), "reward", rl="shaped"), r"^reward\.rl='shaped': point-robot has dense, sparse reward$")


def test_a_section_without_its_own_check_is_accepted(monkeypatch):
    """A plugin's section class need not define ``check``."""
    from dataclasses import dataclass

    @dataclass
    class BareAgentConfig:
        net_size: int = 8

    real = V.get_algorithm("pearl")
    attrs = {"name": "pearl", "agent_config": BareAgentConfig, "strategy_config": real.strategy_config}
    fake = type("FakeAlgorithm", (), {**attrs, "requires": real.requires})()
    monkeypatch.setattr(V, "get_algorithm", lambda name: fake)
    validate(replace(base(), agent=BareAgentConfig()))


def test_memory_bound_of_agents_without_some_sizes():
    from types import SimpleNamespace

    cfg = base()
    c, e = cfg.collect, cfg.eval
    rows = c.meta_batch * c.batch_size
    ctx = (
        4 * (cfg.env.n_test_tasks + (e.n_train_tasks or cfg.env.n_test_tasks)) * e.num_evals * e.num_steps_per_eval * 3
    )
    # MQL's agent has no encoder: only the five networks count
    mql = base(algo="mql")
    w, n = mql.agent.net_size, mql.agent.n_layers
    assert memory_lower_bound(mql) == 4 * (3 * 5 * (n - 1) * w * w + rows * 5 * n * w) + ctx
    # a plugin agent that names only a width, or only a depth: the missing one counts as 0
    assert memory_lower_bound(replace(cfg, agent=SimpleNamespace(net_size=64))) == ctx
    assert memory_lower_bound(replace(cfg, agent=SimpleNamespace(n_layers=3))) == ctx
    # three layers (two hidden-to-hidden weight matrices), one layer (none), two evaluation runs
    for layers in (1, 3):
        deep = section(cfg, "agent", n_layers=layers)
        w, h = cfg.agent.net_size, list(cfg.agent.encoder_hidden)
        weights = 5 * (layers - 1) * w * w + h[0] * h[1]
        assert memory_lower_bound(deep) == 4 * (3 * weights + rows * (5 * layers * w + sum(h))) + ctx
    twice = section(cfg, "eval", num_evals=2)
    assert memory_lower_bound(twice) - memory_lower_bound(cfg) == ctx


def test_memory_message_in_gib(monkeypatch):
    cfg = section(base(), "agent", net_size=20_000)
    need = memory_lower_bound(cfg)
    assert 20 * 2**30 < need < 30 * 2**30
    monkeypatch.setattr(V, "_physical_memory", lambda: 8 * 2**30)
    refused(cfg, rf"^agent/collect sizes need at least {need / 2**30:.1f} GiB .*; this machine has 8\.0 GiB$")
