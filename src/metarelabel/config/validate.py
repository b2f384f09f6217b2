"""Validation of a whole run config, before any work starts: ranges, cross-field constraints, the family and its
parameters, and whether the family offers what the algorithm needs (its capabilities)."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
from typing import Any

from metarelabel.algorithms import get_algorithm
from metarelabel.config.overrides import unknown
from metarelabel.config.schema import ConfigError, RunConfig, non_negative, positive
from metarelabel.envs.base import CAPABILITIES, TaskFamily
from metarelabel.envs.registry import family_names, make_family


def validate(cfg: RunConfig) -> RunConfig:
    """Check ``cfg``; raise ConfigError naming the field and what is allowed. Returns ``cfg`` unchanged.

    The trainer calls this once per run (:func:`metarelabel.train.train`).
    """
    _check_names(cfg)
    _check_numbers(cfg)
    algo = get_algorithm(cfg.algo)
    if algo.name != cfg.algo:
        raise ConfigError(f"algo: {cfg.algo!r} is an alias; the config must hold the name {algo.name!r}")
    for section, cls in (("agent", algo.agent_config), ("relabel", algo.strategy_config)):
        value = getattr(cfg, section)
        if type(value) is not cls:
            raise ConfigError(
                f"{section}: {cfg.algo} takes a {cls.__name__} section, got {type(value).__name__} "
                "(build configs with make_config, or set algo first)"
            )
        _check_section(section, value)
    _check_collect_eval(cfg)
    _check_memory(cfg)
    family = _check_family(cfg)
    missing = sorted(algo.requires - family.capabilities)
    if missing:
        what = "; ".join(f"{m} ({CAPABILITIES[m]})" for m in missing)
        raise ConfigError(f"algo {cfg.algo} needs what family {cfg.env.family} does not provide: {what}")
    for consumer in ("rl", "context", "eval"):
        kind = getattr(cfg.reward, consumer)
        if kind not in family.reward_kinds:
            raise ConfigError(
                f"reward.{consumer}={kind!r}: {cfg.env.family} has {', '.join(family.reward_kinds)} reward"
            )
    return cfg


def _check_section(section: str, value: object) -> None:
    check = getattr(value, "check", None)
    if check is None:
        return
    try:
        check()
    except ConfigError as e:
        raise ConfigError(f"{section}.{e}") from None


def _check_collect_eval(cfg: RunConfig) -> None:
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
    for name in ("num_initial_steps", "num_steps_prior", "num_steps_posterior", "num_extra_rl_steps_posterior"):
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
    if cfg.wandb and importlib.util.find_spec("wandb") is None:
        raise ConfigError("wandb=true needs the wandb package: pip install 'metarelabel[wandb]'")
    if not (cfg.device in ("auto", "cpu", "cuda") or cfg.device.startswith("cuda:")):
        raise ConfigError(f"device: {cfg.device!r} is not allowed; allowed: auto, cpu, cuda, cuda:N")
    if c.embedding_batch_size > c.replay_buffer_size:
        raise ConfigError(
            f"collect.embedding_batch_size ({c.embedding_batch_size}) exceeds what a task's buffer can hold "
            f"(collect.replay_buffer_size = {c.replay_buffer_size})"
        )
    if cfg.env.n_train_tasks is not None and c.num_tasks_sample > cfg.env.n_train_tasks:
        raise ConfigError(
            f"collect.num_tasks_sample ({c.num_tasks_sample}) exceeds env.n_train_tasks ({cfg.env.n_train_tasks})"
        )


def _check_family(cfg: RunConfig) -> TaskFamily:
    """The family exists and accepts ``env.params`` (building it is cheap: no simulator is started)."""
    env = cfg.env
    if env.family not in family_names():
        raise ConfigError(unknown("family", env.family, family_names()))
    try:
        return make_family(env.family, **env.params)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"env.params: {e}") from e


MAX_INT = 2**31 - 1
"""Largest value of an integer setting (sizes, counts); larger ones overflow index arithmetic or memory."""
MAX_SEED = 2**63 - 1


def _check_names(cfg: RunConfig) -> None:
    for key, value in (("algo", cfg.algo), ("env.family", cfg.env.family), ("device", cfg.device)):
        if not isinstance(value, str) or not value.strip():
            raise ConfigError(f"{key}: must be a non-empty name, got {value!r}")


def _leaves(obj: Any, prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            out += _leaves(v, f"{prefix}{f.name}.")
        elif isinstance(v, tuple):
            out += [(f"{prefix}{f.name}[{i}]", x) for i, x in enumerate(v)]
        else:
            out.append((prefix + f.name, v))
    return out


def _check_numbers(cfg: RunConfig) -> None:
    """Every number of every section (the algorithm's own included) is finite and of a size that can work."""
    for key, v in _leaves(cfg):
        if isinstance(v, bool):
            continue
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{key}: must be a finite number, got {v!r}")
        if isinstance(v, int):
            if key == "seed":
                if not 0 <= v <= MAX_SEED:
                    raise ConfigError(f"seed: must be an integer in [0, 2**63 - 1], got {v!r}")
            elif abs(v) > MAX_INT:
                raise ConfigError(f"{key}: {v!r} is too large (at most {MAX_INT})")


def _physical_memory() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, OSError, ValueError):
        return None


def memory_lower_bound(cfg: RunConfig) -> int:
    """A lower bound in bytes of what a run needs: float32 weights of the policy, twin Q, V and target V networks
    and their Adam moments, plus one gradient step's hidden activations. Only an obvious excess is refused."""
    a = cfg.agent
    width, layers = int(getattr(a, "net_size", 0)), int(getattr(a, "n_layers", 0))
    hidden = [int(h) for h in getattr(a, "encoder_hidden", ())]
    nets = 5  # policy, Q1, Q2, V, target V
    weights = nets * max(layers - 1, 0) * width * width + sum(x * y for x, y in zip(hidden, hidden[1:], strict=False))
    rows = cfg.collect.meta_batch * cfg.collect.batch_size
    activations = rows * (nets * layers * width + sum(hidden))
    e = cfg.eval
    n_eval_tasks = (cfg.env.n_test_tasks or 1) + (e.n_train_tasks or cfg.env.n_test_tasks or 1)
    eval_context = n_eval_tasks * e.num_evals * e.num_steps_per_eval * 3  # >= 3 floats per context transition
    return 4 * (3 * weights + activations + eval_context)


def _check_memory(cfg: RunConfig) -> None:
    total = _physical_memory()
    need = memory_lower_bound(cfg)
    if total is not None and need > total:
        raise ConfigError(
            f"agent/collect sizes need at least {need / 2**30:.1f} GiB of memory (network widths, meta_batch x "
            f"batch_size); this machine has {total / 2**30:.1f} GiB"
        )
