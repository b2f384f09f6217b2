"""The typed configuration tree of a run, its presets, and ``key=value`` overrides.

A run is described by one frozen :class:`RunConfig` that nests one dataclass per component. Every field has a
docstring (the string literal under it) that ``metarelabel train --help-config`` prints. Presets are named
functions of the family: ``paper`` reproduces the reference configuration (oyster's JSON configs on top of its
``default.py``), ``fast`` is sized for a 2-core CPU. Overrides use dotted keys: ``agent.kl_lambda=0.5``.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import json
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, Literal

RewardKind = Literal["dense", "sparse"]


class ConfigError(ValueError):
    """A configuration value or key is invalid. The message says what is wrong and what is allowed."""


@dataclass(frozen=True)
class EnvConfig:
    family: str = "point-robot"
    """Task family name (see ``metarelabel list``)."""
    params: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the family's constructor, e.g. ``{"goal_radius": 1.5}``."""
    n_train_tasks: int | None = None
    """Number of meta-training tasks; None = the paper's count for the family."""
    n_test_tasks: int | None = None
    """Number of held-out meta-test tasks; None = the paper's count for the family."""


@dataclass(frozen=True)
class AgentConfig:
    """PEARL's networks and losses (REFERENCE Part A §2-3)."""

    latent_dim: int = 5
    """Size of the latent task variable z."""
    net_size: int = 300
    """Width of every hidden layer of the policy, Q and V networks."""
    n_layers: int = 3
    """Number of hidden layers of the policy, Q and V networks."""
    encoder_hidden: tuple[int, ...] = (200, 200, 200)
    """Hidden layer widths of the context encoder."""
    use_information_bottleneck: bool = True
    """Probabilistic encoder (product of Gaussians + KL); False = deterministic mean embedding."""
    use_next_obs_in_context: bool = False
    """Context transitions are (s, a, r, s') instead of (s, a, r); needed when dynamics vary."""
    policy_lr: float = 3e-4
    """Adam learning rate of the policy."""
    qf_lr: float = 3e-4
    """Adam learning rate of the twin Q."""
    vf_lr: float = 3e-4
    """Adam learning rate of V."""
    context_lr: float = 3e-4
    """Adam learning rate of the context encoder."""
    kl_lambda: float = 0.1
    """Weight of the KL(q(z|c) || N(0, I)) term, summed over the meta-batch's tasks as in the reference."""
    reward_scale: float = 5.0
    """Multiplier of the reward in the Q target (PEARL's effective inverse temperature; no entropy tuning)."""
    discount: float = 0.99
    """Discount factor gamma."""
    soft_target_tau: float = 0.005
    """Polyak rate of the target V network."""
    policy_mean_reg: float = 1e-3
    """Weight of mean(mu^2) in the policy loss."""
    policy_std_reg: float = 1e-3
    """Weight of mean(log sigma^2) in the policy loss."""
    policy_pre_activation_reg: float = 0.0
    """Weight of mean(pre-tanh action^2) summed over action dims in the policy loss."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """Gradient-step matmuls in fp32, or bf16 under autocast (weights, losses, optimizer stay fp32; performance.md)."""


@dataclass(frozen=True)
class RewardConfig:
    """Which reward variant each consumer sees. PEARL-dense: all dense; PEARL-sparse: all sparse;
    the dense "oracle" of HTR: ``rl=dense, context=dense, eval=sparse``."""

    rl: RewardKind = "dense"
    """Reward in the critic's targets (the RL batch)."""
    context: RewardKind = "dense"
    """Reward in the encoder's context transitions (training and adaptation)."""
    eval: RewardKind = "dense"
    """Reward reported as return in evaluation."""


@dataclass(frozen=True)
class RelabelConfig:
    """Relabeling strategy of the meta-batch (``relabel/``). ``none`` is PEARL."""

    strategy: str = "none"
    """Strategy name: none, htr-ser (Single Episode Relabeling), htr-ec (Episode Clustering); aliases ser, ec."""
    k: float = 0.8
    """Relabeling probability K per task slot of a meta-batch (HTR §5.3: 0.5-0.8 work)."""
    k_anneal_iterations: int = 0
    """Anneal K linearly to 0 over this many iterations (0 = constant K; HTR §4.4)."""
    hindsight_state: Literal["final", "future"] = "final"
    """SER: hindsight task from the episode's last transition (final) or a uniformly random one (future)."""
    only_unrewarded: bool = False
    """SER: relabel only tasks whose collected data never held a non-zero true reward (HTR §4.4)."""
    ec_cell_size: float = 0.2
    """EC: side of the grid cells that discretise the task space into hindsight tasks."""
    ec_max_cells: int = 1024
    """EC: most hindsight buffers kept; episodes of further cells are dropped (counted)."""
    ec_buffer_size: int = 20_000
    """EC: capacity of each hindsight buffer (a ring: the most recent transitions)."""
    ec_exploration_ratio: float = 1.0
    """EC: other episodes added (relabelled) per episode that reached a cell, to keep exploratory data."""


@dataclass(frozen=True)
class CollectConfig:
    """Meta-training schedule and data collection (oyster ``algo_params``)."""

    num_iterations: int = 500
    """Meta-training iterations."""
    num_initial_steps: int = 2000
    """Steps collected per train task before training, with z from the prior."""
    num_tasks_sample: int = 5
    """Train tasks collected per iteration (collected together, drawn without replacement)."""
    num_steps_prior: int = 400
    """Steps per sampled task with z from the prior (to RL and encoder buffers)."""
    num_steps_posterior: int = 0
    """Steps per sampled task with z from the posterior, re-inferred after each trajectory (to both buffers)."""
    num_extra_rl_steps_posterior: int = 400
    """Steps per sampled task with z from the posterior, added to the RL buffer only."""
    num_train_steps_per_itr: int = 2000
    """Gradient steps per iteration."""
    meta_batch: int = 16
    """Tasks per gradient step (drawn with replacement from the train tasks)."""
    batch_size: int = 256
    """RL transitions per task per gradient step."""
    embedding_batch_size: int = 64
    """Context transitions per task per gradient step and per posterior inference during collection."""
    replay_buffer_size: int = 1_000_000
    """Capacity per task of the RL buffer (and of the encoder buffer); storage grows on demand."""


@dataclass(frozen=True)
class EvalConfig:
    """PEARL's online-adaptation evaluation (oyster ``collect_paths``)."""

    every: int = 1
    """Evaluate every this many iterations (and always after the last one)."""
    num_evals: int = 2
    """Independent adaptation runs per task."""
    num_steps_per_eval: int = 600
    """Steps per adaptation run: num_steps_per_eval / horizon trajectories."""
    num_exp_traj_eval: int = 1
    """Leading trajectories of each run that act with z from the prior (posterior-sampling exploration)."""
    deterministic: bool = True
    """Act with the policy's mean action during evaluation."""
    n_train_tasks: int | None = None
    """Train tasks evaluated (drawn with replacement, as the reference); None = as many as test tasks."""


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a run. Saved as ``config.json`` in the run directory."""

    algo: str = "pearl"
    """Meta-RL algorithm (see ``metarelabel list``)."""
    preset: str = "paper"
    """Name of the preset this config was built from (informational)."""
    seed: int = 0
    """Seed of every RNG of the run (tasks, environments, networks, sampling)."""
    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    relabel: RelabelConfig = field(default_factory=RelabelConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    device: str = "auto"
    """'auto' (CUDA if available, else CPU), 'cpu', 'cuda' or 'cuda:N'."""
    num_threads: int = 1
    """torch intra-op threads on CPU (1 is the steadiest on small shared machines)."""
    checkpoint_every: int = 10
    """Write a checkpoint every this many iterations (and after the last one)."""
    checkpoint_buffers: bool = True
    """Store the replay buffers in checkpoints; without them a run cannot be resumed exactly (--resume refuses)."""
    tensorboard: bool = True
    """Also write TensorBoard event files."""
    progress_bar: bool = True
    """Show a progress bar with the latest evaluation."""


# --------------------------------------------------------------------------------------------- presets

ALGOS: dict[str, str] = {"pearl": "none", "htr-ser": "htr-ser", "htr-ec": "htr-ec"}
"""Algorithm name -> the relabel strategy it means (HTR = PEARL + hindsight task relabeling)."""
PRESET_NAMES: tuple[str, ...] = ("paper", "fast")


def _point_robot_paper(cfg: RunConfig) -> RunConfig:
    """oyster ``configs/sparse-point-robot.json`` on top of ``default.py`` (REFERENCE Part A §2b)."""
    return replace(
        cfg,
        env=replace(cfg.env, n_train_tasks=80, n_test_tasks=20),
        agent=replace(cfg.agent, discount=0.90, reward_scale=100.0, kl_lambda=1.0),
        collect=replace(
            cfg.collect,
            num_initial_steps=200,
            num_tasks_sample=10,
            num_steps_prior=100,
            num_steps_posterior=900,
            num_extra_rl_steps_posterior=0,
            num_train_steps_per_itr=1000,
            embedding_batch_size=1024,
        ),
        eval=replace(cfg.eval, num_steps_per_eval=400, num_exp_traj_eval=5),
    )


def _point_robot_fast(cfg: RunConfig) -> RunConfig:
    """A CPU-sized point-robot setting: smaller nets and batches, same protocol (docs/pearl.md)."""
    cfg = _point_robot_paper(cfg)
    lr = 1e-3  # smaller nets and ~30x fewer gradient steps than the paper: a larger step size compensates
    return replace(
        cfg,
        agent=replace(
            cfg.agent,
            net_size=64,
            n_layers=2,
            encoder_hidden=(64, 64),
            policy_lr=lr,
            qf_lr=lr,
            vf_lr=lr,
            context_lr=lr,
        ),
        collect=replace(
            cfg.collect,
            num_iterations=40,
            num_tasks_sample=10,
            num_steps_prior=40,
            num_steps_posterior=100,
            num_train_steps_per_itr=400,
            meta_batch=8,
            batch_size=128,
            embedding_batch_size=128,
            replay_buffer_size=100_000,
        ),
        eval=replace(cfg.eval, every=5, num_evals=1, num_steps_per_eval=200, num_exp_traj_eval=2),
        checkpoint_every=10,
    )


def _sparse(preset: Callable[[RunConfig], RunConfig]) -> Callable[[RunConfig], RunConfig]:
    """The same preset, trained and evaluated on the sparse reward only (HTR's setting)."""

    def apply(cfg: RunConfig) -> RunConfig:
        return replace(preset(cfg), reward=RewardConfig(rl="sparse", context="sparse", eval="sparse"))

    apply.__doc__ = f"{preset.__doc__} Sparse reward everywhere."
    return apply


PRESETS: dict[str, dict[str, Callable[[RunConfig], RunConfig]]] = {
    "point-robot": {"paper": _point_robot_paper, "fast": _point_robot_fast},
    "point-robot-far": {"paper": _sparse(_point_robot_paper), "fast": _sparse(_point_robot_fast)},
}


def _add_mujoco_presets() -> None:
    """Merge the MuJoCo families' presets (``presets_mujoco`` imports neither mujoco nor this module)."""
    from metarelabel.presets_mujoco import MUJOCO_PRESETS

    PRESETS.update(MUJOCO_PRESETS)


_add_mujoco_presets()


def make_config(family: str = "point-robot", preset: str = "fast", algo: str = "pearl", **top: Any) -> RunConfig:
    """Build a preset config for a family. Extra keyword arguments set top-level fields (e.g. ``seed=3``)."""
    if family not in PRESETS:
        raise ConfigError(_unknown("family", family, list(PRESETS)))
    if preset not in PRESETS[family]:
        raise ConfigError(_unknown("preset", preset, list(PRESETS[family])))
    if algo not in ALGOS:
        raise ConfigError(_unknown("algo", algo, list(ALGOS)))
    cfg = RunConfig(algo=algo, preset=preset, env=EnvConfig(family=family))
    cfg = PRESETS[family][preset](cfg)
    cfg = replace(cfg, relabel=replace(cfg.relabel, strategy=ALGOS[algo]))
    if top:
        cfg = apply_overrides(cfg, {k: v for k, v in top.items()})
    return cfg


# --------------------------------------------------------------------------------------------- overrides


def _unknown(what: str, name: str, valid: list[str]) -> str:
    close = difflib.get_close_matches(name, valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"unknown {what} {name!r}{hint}; valid: {', '.join(valid)}"


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def all_keys(cls: type = RunConfig, prefix: str = "") -> list[str]:
    """Every dotted leaf key of the config tree."""
    keys: list[str] = []
    hints = _field_types(cls)
    for f in fields(cls):
        t = hints[f.name]
        if isinstance(t, type) and is_dataclass(t):
            keys += all_keys(t, prefix + f.name + ".")
        else:
            keys.append(prefix + f.name)
    return keys


def _coerce(key: str, value: Any, tp: Any) -> Any:
    """Convert ``value`` (possibly a string from the command line) to type ``tp`` or raise ConfigError."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or origin is getattr(__import__("types"), "UnionType", None):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(key, value, a)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{key}: invalid value {value!r}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{key}: {value!r} is not allowed; allowed: {', '.join(map(str, args))}")
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "false", "0", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{key}: expected a boolean (true/false), got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value.replace("_", ""))
            except ValueError:
                try:
                    f = float(value)
                except ValueError:
                    f = float("nan")
                if f == f and f.is_integer() and abs(f) < 2**62:
                    return int(f)
        raise ConfigError(f"{key}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{key}: expected a string, got {value!r}")
    if origin is tuple:
        if isinstance(value, str):
            try:
                value = ast.literal_eval(value) if value.strip() else ()
            except (ValueError, SyntaxError) as e:
                raise ConfigError(f"{key}: expected a tuple like (64, 64), got {value!r}") from e
            if isinstance(value, int):
                value = (value,)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a tuple, got {value!r}")
        elem = args[0] if args else Any
        return tuple(_coerce(f"{key}[{i}]", v, elem) for i, v in enumerate(value))
    if origin is dict:
        if isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError as e:
                raise ConfigError(f"{key}: expected a JSON object, got {value!r}") from e
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is Any:
        if isinstance(value, str):
            try:
                return ast.literal_eval(value)
            except (ValueError, SyntaxError):
                return value
        return value
    raise ConfigError(f"{key}: unsupported type {tp}")


def _set(cfg: Any, path: list[str], value: Any, full_key: str) -> Any:
    cls = type(cfg)
    hints = _field_types(cls)
    names = [f.name for f in fields(cls)]
    head = path[0]
    if head not in names:
        prefix = full_key[: len(full_key) - len(".".join(path))]
        valid = [k for k in all_keys() if k.startswith(prefix)] or all_keys()
        raise ConfigError(_unknown("config key", full_key, valid))
    tp = hints[head]
    cur = getattr(cfg, head)
    if is_dataclass(cur):
        if len(path) == 1:
            if isinstance(value, Mapping):
                for k, v in value.items():
                    cur = _set(cur, [k], v, f"{full_key}.{k}")
                return replace(cfg, **{head: cur})
            raise ConfigError(f"{full_key}: is a section; set one of its keys, e.g. {full_key}.{fields(cur)[0].name}")
        return replace(cfg, **{head: _set(cur, path[1:], value, full_key)})
    if typing.get_origin(tp) is dict and len(path) > 1:
        # env.params.goal_radius=1.5 sets one entry of a free-form mapping
        new = dict(cur)
        new[".".join(path[1:])] = _coerce(full_key, value, Any)
        return replace(cfg, **{head: new})
    if len(path) > 1:
        raise ConfigError(_unknown("config key", full_key, all_keys()))
    return replace(cfg, **{head: _coerce(full_key, value, tp)})


def apply_overrides(cfg: RunConfig, overrides: Mapping[str, Any]) -> RunConfig:
    """Apply ``{"agent.kl_lambda": "0.5", ...}`` (strings are parsed by the field's type)."""
    for key, value in overrides.items():
        cfg = _set(cfg, key.split("."), value, key)
    return cfg


def parse_override_args(items: list[str]) -> dict[str, str]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": "1", "c": "x"}``; raise ConfigError on items without ``=``."""
    out: dict[str, str] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value (e.g. agent.kl_lambda=0.5)")
        k, v = item.split("=", 1)
        out[k.strip()] = v
    return out


# --------------------------------------------------------------------------------------------- validation


def validate(cfg: RunConfig) -> RunConfig:
    """Check ranges and cross-field constraints; raise ConfigError naming the field and what is allowed."""

    def positive(key: str, v: float | int | None) -> None:
        if v is not None and not v > 0:
            raise ConfigError(f"{key}: must be > 0, got {v!r}")

    def non_negative(key: str, v: float | int) -> None:
        if not v >= 0:
            raise ConfigError(f"{key}: must be >= 0, got {v!r}")

    if cfg.algo not in ALGOS:
        raise ConfigError(_unknown("algo", cfg.algo, list(ALGOS)))
    _check_relabel(cfg)
    for name in (
        "latent_dim",
        "net_size",
        "n_layers",
        "policy_lr",
        "qf_lr",
        "vf_lr",
        "context_lr",
        "reward_scale",
    ):
        positive(f"agent.{name}", getattr(cfg.agent, name))
    for name in ("kl_lambda", "policy_mean_reg", "policy_std_reg", "policy_pre_activation_reg"):
        non_negative(f"agent.{name}", getattr(cfg.agent, name))
    if not 0.0 <= cfg.agent.discount <= 1.0:
        raise ConfigError(f"agent.discount: must be in [0, 1], got {cfg.agent.discount!r}")
    if not 0.0 < cfg.agent.soft_target_tau <= 1.0:
        raise ConfigError(f"agent.soft_target_tau: must be in (0, 1], got {cfg.agent.soft_target_tau!r}")
    for i, h in enumerate(cfg.agent.encoder_hidden):
        positive(f"agent.encoder_hidden[{i}]", h)
    c = cfg.collect
    for name in (
        "num_iterations",
        "num_tasks_sample",
        "num_train_steps_per_itr",
        "meta_batch",
        "batch_size",
        "embedding_batch_size",
        "replay_buffer_size",
    ):
        positive(f"collect.{name}", getattr(c, name))
    for name in (
        "num_initial_steps",
        "num_steps_prior",
        "num_steps_posterior",
        "num_extra_rl_steps_posterior",
    ):
        non_negative(f"collect.{name}", getattr(c, name))
    if c.num_initial_steps + c.num_steps_prior + c.num_steps_posterior == 0:
        raise ConfigError(
            "collect: num_initial_steps, num_steps_prior and num_steps_posterior are all 0; "
            "the encoder buffer would stay empty"
        )
    e = cfg.eval
    for name in ("every", "num_evals", "num_steps_per_eval"):
        positive(f"eval.{name}", getattr(e, name))
    non_negative("eval.num_exp_traj_eval", e.num_exp_traj_eval)
    positive("eval.n_train_tasks", e.n_train_tasks)
    positive("env.n_train_tasks", cfg.env.n_train_tasks)
    positive("env.n_test_tasks", cfg.env.n_test_tasks)
    positive("num_threads", cfg.num_threads)
    positive("checkpoint_every", cfg.checkpoint_every)
    if not (cfg.device in ("auto", "cpu", "cuda") or cfg.device.startswith("cuda:")):
        raise ConfigError(f"device: {cfg.device!r} is not allowed; allowed: auto, cpu, cuda, cuda:N")
    if c.embedding_batch_size > c.replay_buffer_size:
        raise ConfigError(
            f"collect.embedding_batch_size ({c.embedding_batch_size}) exceeds what a task's buffer can hold "
            f"(collect.replay_buffer_size = {c.replay_buffer_size})"
        )
    _check_family(cfg.env)
    if c.num_tasks_sample > (cfg.env.n_train_tasks or 10**9):
        raise ConfigError(
            f"collect.num_tasks_sample ({c.num_tasks_sample}) exceeds env.n_train_tasks ({cfg.env.n_train_tasks})"
        )
    return cfg


def _check_relabel(cfg: RunConfig) -> None:
    from metarelabel.relabel.registry import canonical

    r = cfg.relabel
    try:
        strategy = canonical(r.strategy)
    except ValueError as e:
        raise ConfigError(f"relabel.strategy: {e}") from e
    if strategy != ALGOS[cfg.algo]:
        raise ConfigError(
            f"relabel.strategy={r.strategy!r} contradicts algo={cfg.algo!r} (which means {ALGOS[cfg.algo]!r}); "
            f"choose the algorithm with --algo ({', '.join(ALGOS)})"
        )
    if not 0.0 <= r.k <= 1.0:
        raise ConfigError(f"relabel.k: must be in [0, 1], got {r.k!r}")
    if r.k_anneal_iterations < 0:
        raise ConfigError(f"relabel.k_anneal_iterations: must be >= 0, got {r.k_anneal_iterations!r}")
    if not r.ec_cell_size > 0:
        raise ConfigError(f"relabel.ec_cell_size: must be > 0, got {r.ec_cell_size!r}")
    for name in ("ec_max_cells", "ec_buffer_size"):
        if getattr(r, name) < 1:
            raise ConfigError(f"relabel.{name}: must be > 0, got {getattr(r, name)!r}")
    if not r.ec_exploration_ratio >= 0:
        raise ConfigError(f"relabel.ec_exploration_ratio: must be >= 0, got {r.ec_exploration_ratio!r}")


def _check_family(env: EnvConfig) -> None:
    """The family exists and accepts ``env.params`` (building it is cheap: no simulator is started)."""
    from metarelabel.envs.registry import family_names, make_family

    if env.family not in family_names():
        raise ConfigError(_unknown("family", env.family, family_names()))
    try:
        make_family(env.family, **env.params)
    except TypeError as e:
        raise ConfigError(f"env.params: {e}") from e
    except ValueError as e:
        raise ConfigError(f"env.params: {e}") from e


# --------------------------------------------------------------------------------------------- (de)serialisation


def flatten_dict(d: Any, prefix: str = "") -> dict[str, Any]:
    """``{"agent": {"kl_lambda": 1}}`` -> ``{"agent.kl_lambda": 1}``; non-empty mappings are descended into.

    A non-mapping ``d`` gives ``{prefix: d}``. Keys already dotted stay as they are.
    """
    if not isinstance(d, Mapping):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping) and v:
            out.update(flatten_dict(v, key))
        else:
            out[key] = v
    return out


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain JSON-ready dict of a config dataclass (tuples become lists)."""
    return dataclasses.asdict(cfg)


def from_dict(d: Mapping[str, Any]) -> RunConfig:
    """Rebuild a :class:`RunConfig` from :func:`to_dict` output (or a JSON file), with the override type checks."""
    if not isinstance(d, Mapping):
        raise ConfigError(f"a config must be a JSON object, got {type(d).__name__}")
    cfg = RunConfig()
    for k, v in d.items():
        cfg = _set(cfg, [k], v, k)
    return cfg


def config_help(cls: type = RunConfig, prefix: str = "") -> list[tuple[str, str, str]]:
    """``(dotted key, type, docstring)`` for every leaf field, read from the attribute docstrings in this file."""
    import inspect

    src = inspect.getsource(cls)
    docs: dict[str, str] = {}
    tree = ast.parse(src)
    body = tree.body[0].body  # type: ignore[attr-defined]
    for a, b in zip(body, body[1:], strict=False):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            docs[a.target.id] = " ".join(str(b.value.value).split())  # type: ignore[union-attr]
    out: list[tuple[str, str, str]] = []
    hints = _field_types(cls)
    for f in fields(cls):
        t = hints[f.name]
        if isinstance(t, type) and is_dataclass(t):
            out += config_help(t, prefix + f.name + ".")
        else:
            out.append((prefix + f.name, str(t).replace("typing.", ""), docs.get(f.name, "")))
    return out
