"""The schema of a run's configuration: one frozen dataclass per component, nested in :class:`RunConfig`.

Every field has a docstring (the string literal under it) that ``metarelabel train --help-config`` prints. This
module is the foundation of the config package: it imports nothing else of the library, so agents and strategies
can import their config types from here without an import cycle.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

RewardKind = Literal["dense", "sparse"]


class ConfigError(ValueError):
    """A configuration value or key is invalid. The message says what is wrong and what is allowed."""


@dataclass(frozen=True)
class StrategyConfig:
    """Settings of a relabel/transfer strategy: the base class has none (PEARL's own sampling).

    A strategy with settings subclasses this next to its code (``relabel/<strategy>.py``) with one field and one
    docstring per setting, and checks their ranges in :meth:`check`. The algorithm registry
    (``metarelabel/algorithms.py``) says which class the ``relabel`` section of a run holds.
    """

    def check(self) -> None:
        """Raise :class:`ConfigError` ``"<field>: <what is wrong>"`` for an out-of-range setting."""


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
    precision: Literal["fp32", "bf16", "auto"] = "fp32"
    """Gradient-step matmuls in fp32, or bf16 under autocast (weights, losses, optimizer stay fp32; performance.md).
    ``auto``: bf16 only where it is native on the device (AMX/AVX-512-BF16, or CUDA sm_80+) and a one-off probe of
    the agent's network shape finds it at least 1.2x faster, else fp32; the choice is printed, recorded in
    ``meta.json`` and kept by a resumed run (agents/precision.py)."""
    fused: bool = False
    """The gradient step with hand-written backward passes instead of autograd (agents/fused.py; the same losses and
    updates to float tolerance). Needs ``use_information_bottleneck`` and ``precision=fp32``; batches with per-row
    weights or bootstrap targets take the plain path. Off by default (docs/performance.md has the timings)."""
    compile: bool = False
    """The fused step (``fused`` is implied, with its needs) after its noise draws, both halves, both Adam steps and
    the target update, as one graph through ``torch.compile`` (inductor; on a CPU it needs a C++ compiler, on a GPU
    triton). The same losses and updates to float tolerance; the first step runs eagerly, and compiling takes tens
    of seconds once per process and shape. Off by default (docs/performance.md has the timings)."""
    init: Literal["rlkit", "fan_in"] = "rlkit"
    """Bound b of the hidden layers' U(-b, b) weights (bias 0.1 in both). ``rlkit`` (the reference's
    ``ptu.fanin_init``): it takes ``size[0]`` of an ``nn.Linear`` weight, which is ``[out, in]``, so despite its name
    b = 1/sqrt(out_features) (a 5-input, 200-unit layer gets 0.071). ``fan_in``: b = 1/sqrt(in_features) (0.447
    there), this library's scheme before the option existed. Output layers U(+-3e-3) and policy heads U(+-1e-3) in
    both."""

    def check(self) -> None:
        """Raise :class:`ConfigError` ``"<field>: <what is wrong>"`` for an out-of-range setting."""
        for name in ("latent_dim", "net_size", "n_layers", "policy_lr", "qf_lr", "vf_lr", "context_lr", "reward_scale"):
            positive(name, getattr(self, name))
        for name in ("kl_lambda", "policy_mean_reg", "policy_std_reg", "policy_pre_activation_reg"):
            non_negative(name, getattr(self, name))
        in_unit_interval("discount", self.discount)
        if not 0.0 < self.soft_target_tau <= 1.0:
            raise ConfigError(f"soft_target_tau: must be in (0, 1], got {self.soft_target_tau!r}")
        for i, h in enumerate(self.encoder_hidden):
            positive(f"encoder_hidden[{i}]", h)
        if self.init not in ("rlkit", "fan_in"):
            raise ConfigError(f"init: must be 'rlkit' or 'fan_in', got {self.init!r}")
        for name in ("fused", "compile"):  # compile runs the fused step, so it has the fused step's needs
            if getattr(self, name) and not self.use_information_bottleneck:
                raise ConfigError(
                    f"{name}: needs use_information_bottleneck=true (no point-estimate path in the fused step)"
                )
            if getattr(self, name) and self.precision != "fp32":
                raise ConfigError(
                    f"{name}: needs precision=fp32 (the fused step has no autocast), got {self.precision!r}"
                )


@dataclass(frozen=True)
class RewardConfig:
    """Which reward variant each consumer sees. PEARL-dense: all dense; PEARL-sparse: all sparse;
    the "oracle" of HTR (oyster's ``sparse_rewards=1``): ``rl=dense, context=sparse, eval=sparse``."""

    rl: RewardKind = "dense"
    """Reward in the critic's targets (the RL batch)."""
    context: RewardKind = "dense"
    """Reward in the encoder's context transitions (training and adaptation)."""
    eval: RewardKind = "dense"
    """Reward reported as return in evaluation."""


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
    relabel: StrategyConfig = field(default_factory=StrategyConfig)
    """The chosen algorithm's relabel/transfer strategy settings (its own dataclass; ``metarelabel list``)."""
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
    wandb: bool = False
    """Also log to Weights & Biases: the progress.csv scalars and this config (needs ``pip install
    'metarelabel[wandb]'``; project, entity and mode from WANDB_PROJECT (default metarelabel), WANDB_ENTITY and
    WANDB_MODE, e.g. offline)."""
    progress_bar: bool = True
    """Show a progress bar with the latest evaluation."""


# --------------------------------------------------------------------------------------------- helpers


def positive(key: str, v: float | int | None) -> None:
    """ConfigError unless ``v`` is None or > 0."""
    if v is not None and not v > 0:
        raise ConfigError(f"{key}: must be > 0, got {v!r}")


def non_negative(key: str, v: float | int) -> None:
    """ConfigError unless ``v`` >= 0."""
    if not v >= 0:
        raise ConfigError(f"{key}: must be >= 0, got {v!r}")


def in_unit_interval(key: str, v: float) -> None:
    """ConfigError unless ``0 <= v <= 1``."""
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{key}: must be in [0, 1], got {v!r}")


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
