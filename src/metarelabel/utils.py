"""Seeding and device selection, decided once at the entry point and passed down."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from metarelabel.config.schema import ConfigError


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU.

    Raises:
        ConfigError (a ValueError): a malformed device name, or a CUDA device this machine does not have.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if not isinstance(name, str) or not (name in ("cpu", "cuda") or name.startswith("cuda:")):
        raise ConfigError(f"device {name!r} is not allowed; allowed: auto, cpu, cuda, cuda:N")
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError) as e:
        raise ConfigError(f"device {name!r} is not a valid device name ({e})") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device {name!r} requested but CUDA is not available; use device=cpu or device=auto")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"device {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return dev


@dataclass
class RunRngs:
    """Every RNG of a run, each with its own stream derived from the run's seed.

    Attributes:
        tasks: task split sampling.
        collect_env: initial states during training collection.
        sample: replay sampling and task selection during training.
        eval: evaluation (task draws and initial states).
        init: network initialisation.
        act: latents and action noise during training collection.
        train: latents and action noise inside gradient steps.
        eval_torch: latents during evaluation.
        relabel: the relabeling strategy's own decisions (so ``none`` and K = 0 consume identical randomness).
        relabel_torch: the strategy's own torch stream (sampling inside its networks or models).
    """

    tasks: np.random.Generator
    collect_env: np.random.Generator
    sample: np.random.Generator
    eval: np.random.Generator
    init: torch.Generator
    act: torch.Generator
    train: torch.Generator
    eval_torch: torch.Generator
    relabel: np.random.Generator
    relabel_torch: torch.Generator

    _NP = ("tasks", "collect_env", "sample", "eval", "relabel")
    _TORCH = ("init", "act", "train", "eval_torch", "relabel_torch")

    @classmethod
    def from_seed(cls, seed: int, device: torch.device) -> RunRngs:
        children = np.random.SeedSequence(seed).spawn(10)  # child i is the same whatever the count
        nps = [np.random.default_rng(c) for c in children[:4]]
        gens = [_torch_generator(c, device) for c in children[4:8]]
        relabel = np.random.default_rng(children[8])
        relabel_torch = _torch_generator(children[9], device)
        return cls(nps[0], nps[1], nps[2], nps[3], gens[0], gens[1], gens[2], gens[3], relabel, relabel_torch)

    def state(self) -> dict[str, Any]:
        out: dict[str, Any] = {k: getattr(self, k).bit_generator.state for k in self._NP}
        out.update({k: getattr(self, k).get_state() for k in self._TORCH})
        return out

    def load_state(self, state: dict[str, Any]) -> None:
        for k in self._NP:
            getattr(self, k).bit_generator.state = state[k]
        for k in self._TORCH:
            getattr(self, k).set_state(state[k])


def _torch_generator(seq: np.random.SeedSequence, device: torch.device) -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed(int(seq.generate_state(1, np.uint64)[0] >> np.uint64(1)))
    return g
