"""Seeds as a batch dimension: S independent PEARL runs take their gradient steps as one vectorised step.

Each run keeps its own :class:`~metarelabel.agents.pearl.PearlAgent` (collection, evaluation, relabelling and
checkpoints use it unchanged), but its weights become views into stacked ``[S, ...]`` tensors. One step runs the
agent's own :meth:`~metarelabel.agents.pearl.PearlAgent.critic_part` and
:meth:`~metarelabel.agents.pearl.PearlAgent.actor_part` once, with the stacked weights substituted by
:func:`torch.func.functional_call` and batches stacked along a leading run dimension: the networks apply run s's
weights to row s as one batched matmul per layer (:func:`~metarelabel.agents.networks.linear`), the losses reduce
over trailing dimensions only, and one Adam step updates the stacked tensors. (A first prototype ran
``torch.func.vmap`` over the plain step: it computed the same but was several times slower than one plain step on
the ``fast`` networks in an exploratory timing that is not kept in the repository; its per-operation overhead is
what the small networks cannot afford.) Adam is elementwise and the runs
share no weight, so one optimizer over stacked weights is S independent optimizers, and the sum of the S losses
gives each run exactly its own gradient.

What makes a run here the same as the run alone:

* its noise is drawn from its own generator, in the same order and shapes as its plain step
  (:meth:`~metarelabel.agents.pearl.PearlAgent.update_noise`), outside the vectorised step;
* its batch is sampled by its own trainer, strategy and RNG;
* its optimizer state is written back into its agent's own optimizers before every checkpoint
  (:meth:`SeedBatchedPearl.export_optimizers`), so each run directory holds a checkpoint of the single-run format
  that resumes alone or in a batch.

The vectorised matmuls round differently from the plain ones, so runs agree with their separate twins to float
tolerance at the first step and statistically thereafter, not bit for bit.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator, Sequence

import torch
from torch import nn
from torch.func import functional_call

from metarelabel.agents.adam import adam_step
from metarelabel.agents.pearl import PearlAgent, _ordered_info
from metarelabel.data.types import TorchMetaBatch, TorchTransitions

_FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh")
_OPTIONAL = ("weight", "bootstrap", "history")
_OPTIMIZERS = ("critic_optim", "actor_optim")


class _Parts(nn.Module):
    """Lets :func:`functional_call` run the agent's step parts with substituted weights."""

    def __init__(self, agent: PearlAgent) -> None:
        super().__init__()
        self.agent = agent

    def forward(self, part: str, *args: object) -> object:
        return getattr(self.agent, part)(*args)


_FILL = {"weight": 1.0, "bootstrap": float("nan")}
"""Neutral values of the optional fields for a run whose batch lacks one that another run's has: weight 1, and a
NaN bootstrap (keep ``V_target``). The loss is then exactly the run's own; the diagnostic the field adds is
dropped again (:data:`_FIELD_INFO`)."""
_FIELD_INFO = {"weight": "train/weight_mean", "bootstrap": "train/bootstrap_share"}


def _stack_transitions(ts: Sequence[TorchTransitions]) -> tuple[TorchTransitions, list[set[str]]]:
    """Stack S runs' ``[T, B, ...]`` batches to ``[S, T, B, ...]``; also returns each run's filled-in fields."""
    present = [{k for k in _OPTIONAL if getattr(t, k) is not None} for t in ts]
    union = set().union(*present)
    if "history" in union and any("history" not in p for p in present):
        raise ValueError("some runs' batches have history windows and some not: runs must share a config")
    out = {k: torch.stack([getattr(t, k) for t in ts]) for k in _FIELDS}
    for k in sorted(union):
        rows = [
            getattr(t, k) if k in p else torch.full_like(t.reward, _FILL[k]) for t, p in zip(ts, present, strict=True)
        ]
        out[k] = torch.stack(rows)
    return TorchTransitions(**out), [union - p for p in present]


class SeedBatchedPearl:
    """S :class:`PearlAgent` of one config (different seeds) trained by one vectorised step.

    Args:
        agents: the runs' agents, built as usual; their weights are moved into stacked tensors (the agents then
            read them through views, so every other use of an agent sees its run's current weights).
    """

    def __init__(self, agents: Sequence[PearlAgent]) -> None:
        if len(agents) < 1:
            raise ValueError("SeedBatchedPearl needs at least one agent")
        cfg = agents[0].cfg
        for i, a in enumerate(agents):
            if type(a) is not PearlAgent:
                raise TypeError(f"agent {i} is a {type(a).__name__}; seed batching supports PearlAgent only")
            if a.cfg != cfg:
                raise ValueError(f"agent {i} has another agent config than agent 0: seed batching needs one config")
        self.agents = list(agents)
        self.n_runs = len(agents)
        self.cfg = cfg
        for a in agents[1:]:  # agent.precision=auto probes per agent: the runs of one step take run 0's choice
            a.precision_choice = agents[0].precision_choice
        self.device = agents[0].device
        self._parts = _Parts(agents[0])
        names = [n for n, _ in agents[0].named_parameters()]
        self.params: dict[str, torch.Tensor] = {}
        for n in names:
            stacked = torch.stack([dict(a.named_parameters())[n].detach() for a in agents]).clone()
            self.params[n] = stacked.requires_grad_(dict(agents[0].named_parameters())[n].requires_grad)
        for s, a in enumerate(agents):
            old = dict(a.named_parameters())
            alias = {}
            for n in names:
                mod_name, _, p_name = n.rpartition(".")
                mod = a.get_submodule(mod_name)
                new = nn.Parameter(self.params[n].detach()[s], requires_grad=False)
                mod._parameters[p_name] = new
                alias[id(old[n])] = new
            for opt_name in _OPTIMIZERS:  # the agent's own optimizers now hold the views (for their state only)
                run_opt = getattr(a, opt_name)
                for g in run_opt.param_groups:
                    g["params"] = [alias[id(p)] for p in g["params"]]
                state = defaultdict(dict)
                for p, st in run_opt.state.items():  # a resumed run's loaded Adam state, under the views
                    state[alias[id(p)]] = st
                run_opt.state = state
        self._names = {id(p): n for n, p in agents[0].named_parameters()}
        self.optims = {name: self._stacked_optimizer(getattr(agents[0], name)) for name in _OPTIMIZERS}
        self._target = [self.params[f"target_vf.{n}"] for n, _ in agents[0].target_vf.named_parameters()]
        self._online = [self.params[f"vf.{n}"] for n, _ in agents[0].vf.named_parameters()]
        self.import_optimizers()

    def _stacked_optimizer(self, template: torch.optim.Optimizer) -> torch.optim.Adam:
        groups = []
        for g in template.param_groups:
            groups.append({"params": [self.params[self._names[id(p)]] for p in g["params"]], "lr": g["lr"]})
        d = template.defaults
        return torch.optim.Adam(
            groups, betas=d["betas"], eps=d["eps"], weight_decay=d["weight_decay"], fused=d["fused"]
        )

    # ------------------------------------------------------------------ optimizer state <-> the runs' agents

    def _param_pairs(self, name: str) -> Iterator[tuple[torch.Tensor, list[torch.Tensor]]]:
        """Each stacked parameter of optimizer ``name`` with the runs' own parameters it stacks (one per run)."""
        run_opts = [getattr(a, name) for a in self.agents]
        for gi, g in enumerate(self.optims[name].param_groups):
            for pi, p in enumerate(g["params"]):
                yield p, [o.param_groups[gi]["params"][pi] for o in run_opts]

    def export_optimizers(self) -> None:
        """Write each run's slice of the stacked Adam state into its agent's own optimizers (before a checkpoint)."""
        for name, opt in self.optims.items():
            for a in self.agents:
                getattr(a, name).state.clear()
            for p, run_params in self._param_pairs(name):
                st = opt.state.get(p)
                if not st:
                    continue
                for s, (a, p_run) in enumerate(zip(self.agents, run_params, strict=True)):
                    getattr(a, name).state[p_run] = {
                        "step": st["step"].clone(),
                        "exp_avg": st["exp_avg"][s].clone(),
                        "exp_avg_sq": st["exp_avg_sq"][s].clone(),
                    }

    def import_optimizers(self) -> None:
        """Stack the runs' own optimizer states (fresh, or loaded from their checkpoints) into the shared one."""
        for name, opt in self.optims.items():
            opt.state.clear()
            for p, run_params in self._param_pairs(name):
                states = [getattr(a, name).state.get(p_run) for a, p_run in zip(self.agents, run_params, strict=True)]
                if not any(states):
                    continue
                if not all(states):
                    raise ValueError(f"{name}: some runs have optimizer state and some not; resume them alone")
                steps = {float(st["step"]) for st in states}
                if len(steps) != 1:
                    raise ValueError(f"{name}: the runs have taken different numbers of steps {sorted(steps)}")
                opt.state[p] = {
                    "step": states[0]["step"].clone(),
                    "exp_avg": torch.stack([st["exp_avg"] for st in states]).contiguous(),
                    "exp_avg_sq": torch.stack([st["exp_avg_sq"] for st in states]).contiguous(),
                }

    # ------------------------------------------------------------------ the step

    def update(
        self, batches: Sequence[TorchMetaBatch], generators: Sequence[torch.Generator | None]
    ) -> list[dict[str, torch.Tensor]]:
        """One gradient step of every run: ``batches[s]`` and ``generators[s]`` are run s's (as its plain
        :meth:`PearlAgent.update` would take them). Returns each run's diagnostics."""
        if len(batches) != self.n_runs or len(generators) != self.n_runs:
            raise ValueError(f"expected {self.n_runs} batches and generators, got {len(batches)} and {len(generators)}")
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.agents[0].precision == "bf16"):
            return self._update(batches, generators)

    def _update(
        self, batches: Sequence[TorchMetaBatch], generators: Sequence[torch.Generator | None]
    ) -> list[dict[str, torch.Tensor]]:
        a0 = self.agents[0]
        noise = [a0.update_noise(b.rl, g) for b, g in zip(batches, generators, strict=True)]
        eps_z = None if noise[0][0] is None else torch.stack([n[0] for n in noise])
        eps_a = torch.stack([n[1] for n in noise])
        rl, filled = _stack_transitions([b.rl for b in batches])
        ctx, _ = _stack_transitions([b.context for b in batches])
        params = {f"agent.{k}": v for k, v in self.params.items()}
        q_loss, c_info, actor_in = functional_call(self._parts, params, ("critic_part", rl, ctx, eps_z, eps_a))
        opt = self.optims["critic_optim"]
        opt.zero_grad(set_to_none=True)
        q_loss.sum().backward()
        adam_step(opt)

        av_loss, a_info = functional_call(self._parts, params, ("actor_part", *actor_in))
        opt = self.optims["actor_optim"]
        opt.zero_grad(set_to_none=True)
        av_loss.sum().backward()
        adam_step(opt)

        with torch.no_grad():
            torch._foreach_lerp_(self._target, self._online, self.cfg.soft_target_tau)
        info = _ordered_info(c_info, a_info)
        out = []
        for s in range(self.n_runs):
            drop = {_FIELD_INFO[k] for k in filled[s]}
            out.append({k: v[s].detach() for k, v in info.items() if k not in drop})
        return out
