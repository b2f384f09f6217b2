"""What the machine offers for the gradient step, and ``agent.precision=auto``.

* :func:`cpu_capabilities` and :func:`torch_build` are what ``metarelabel bench`` records beside its timings, so a
  bf16 number can be read against the hardware that produced it (AMX and AVX-512-BF16 make bf16 matmuls native on
  a CPU; without them oneDNN emulates bf16 and it is several times slower than fp32).
* :func:`resolve_precision` turns ``auto`` into ``fp32`` or ``bf16``. bf16 is chosen only where it is native
  (:func:`native_bf16`) **and** a one-off probe finds it faster: forward and backward of one network of the agent's
  width and depth on :data:`PROBE_ROWS` rows, timed under bf16 autocast and in fp32 (best of :data:`PROBE_REPEATS`,
  interleaved), must run at least :data:`PROBE_MIN_SPEEDUP` times faster in bf16. The probe includes autocast's
  casts, which is what makes bf16 lose on small networks even where the matmul itself is faster (docs/performance.md).
  The margin keeps a noisy probe from flipping a close call to bf16. ``fp32`` and ``bf16`` are taken as given.
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

PROBE_ROWS = 1024
"""Rows of the probe's batch (the ``fast`` preset's RL batch is 8 x 128 = 1024)."""
PROBE_REPEATS = 5
"""Timed repetitions of each precision in the probe (the best is kept)."""
PROBE_MIN_SPEEDUP = 1.2
"""bf16 must be this many times faster than fp32 in the probe to be chosen."""

CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16", "avx512_fp16")
"""The ``/proc/cpuinfo`` flags that :func:`cpu_capabilities` reports."""


def native_bf16(device: torch.device) -> bool:
    """Whether bf16 matmuls run natively on ``device`` (CUDA compute capability 8+, or a CPU with AMX/AVX-512-BF16)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported(including_emulation=False)
    if device.type == "cpu":
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    return False


def _cpuinfo(path: Path = Path("/proc/cpuinfo")) -> tuple[str | None, set[str] | None]:
    """Model name and flags of the first processor in ``path``; (None, None) where it is not readable (not Linux)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None, None
    model, flags = None, None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip()
        elif key == "flags" and flags is None:
            flags = set(value.split())
        if model is not None and flags is not None:
            break
    return model, flags


def cpu_capabilities(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict[str, Any]:
    """The CPU's model and its bf16-relevant features: torch's own checks and the kernel's flags.

    ``torch_avx512_bf16`` / ``torch_amx_tile`` are what torch detects (what decides whether oneDNN runs bf16 natively);
    ``flags`` are the ``/proc/cpuinfo`` flags of :data:`CPU_FLAGS` (None where that file does not exist).
    """
    model, flags = _cpuinfo(cpuinfo)
    return {
        "model": model or platform.processor() or platform.machine(),
        "logical_cpus": _cpu_count(),
        "torch_avx512_bf16": bool(torch.cpu._is_avx512_bf16_supported()),
        "torch_amx_tile": bool(torch.cpu._is_amx_tile_supported()),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "flags": None if flags is None else {f: f in flags for f in CPU_FLAGS},
        "native_bf16": native_bf16(torch.device("cpu")),
    }


def _cpu_count() -> int | None:
    import os

    return os.cpu_count()


def torch_build() -> dict[str, Any]:
    """The torch build: version, the CPU libraries it was built with, and CUDA (built for it, and available now)."""
    cuda_available = torch.cuda.is_available()
    return {
        "version": torch.__version__,
        "mkldnn": bool(torch.backends.mkldnn.is_available()),
        "mkl": bool(torch.backends.mkl.is_available()),
        "openmp": bool(torch.backends.openmp.is_available()),
        "cuda_built": torch.version.cuda,
        "cuda_available": cuda_available,
        "cuda_device": torch.cuda.get_device_name(0) if cuda_available else None,
        "cuda_bf16_native": (torch.cuda.is_bf16_supported(including_emulation=False) if cuda_available else None),
    }


@dataclass(frozen=True)
class PrecisionChoice:
    """What ``agent.precision`` resolved to, and why (recorded in the run's ``meta.json``)."""

    requested: str
    chosen: str
    reason: str
    probe_speedup: float | None = None
    """fp32 time / bf16 time of the probe; None where no probe ran."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "requested": self.requested,
            "chosen": self.chosen,
            "reason": self.reason,
            "probe_speedup": self.probe_speedup,
        }


def bf16_probe_speedup(
    in_dim: int,
    hidden: list[int],
    device: torch.device,
    rows: int = PROBE_ROWS,
    repeats: int = PROBE_REPEATS,
) -> float:
    """fp32 time / bf16-autocast time of forward + backward of a ReLU MLP ``in_dim -> hidden -> 1`` on ``rows`` rows.

    Uses its own generator and modules (no global RNG is consumed; nothing of the agent is touched).
    """
    from metarelabel.agents.networks import MLP

    gen = torch.Generator().manual_seed(0)
    with torch.random.fork_rng(devices=[]):  # nn.Linear's default init draws from the global RNG first
        net = MLP(in_dim, 1, hidden, gen, init="fan_in").to(device)
    x = torch.randn(rows, in_dim, generator=gen).to(device)

    def once(bf16: bool) -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t = time.perf_counter()
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            loss = net(x).pow(2).mean()
        loss.backward()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter() - t

    for bf16 in (False, True, False, True):  # warm-up (oneDNN builds its bf16 kernels on first use)
        once(bf16)
    best = {False: float("inf"), True: float("inf")}
    for _ in range(repeats):
        for bf16 in (False, True):
            best[bf16] = min(best[bf16], once(bf16))
    return best[False] / best[True]


def resolve_precision(
    requested: str,
    device: torch.device,
    in_dim: int,
    hidden: list[int],
    native: bool | None = None,
) -> PrecisionChoice:
    """``agent.precision`` -> :class:`PrecisionChoice` (see the module docstring for the rule of ``auto``).

    Args:
        requested: ``fp32``, ``bf16`` or ``auto``.
        device: where the agent's networks live.
        in_dim, hidden: input size and hidden widths of the probe's network (the agent's policy/V shape).
        native: whether bf16 is native on ``device``; default :func:`native_bf16`.

    Raises:
        ValueError: ``requested`` is none of the three.
    """
    if requested in ("fp32", "bf16"):
        return PrecisionChoice(requested, requested, "as configured")
    if requested != "auto":
        raise ValueError(f"agent.precision must be 'fp32', 'bf16' or 'auto', got {requested!r}")
    if native is None:
        native = native_bf16(device)
    if not native:
        return PrecisionChoice(
            "auto", "fp32", f"bf16 is not native on {device.type} here (no AMX/AVX-512-BF16, or a GPU before sm_80)"
        )
    speedup = bf16_probe_speedup(in_dim, hidden, device)
    if speedup >= PROBE_MIN_SPEEDUP:
        return PrecisionChoice(
            "auto", "bf16", f"bf16 is native and {speedup:.2f}x faster in the probe", round(speedup, 3)
        )
    return PrecisionChoice(
        "auto",
        "fp32",
        f"bf16 is native but only {speedup:.2f}x as fast in the probe (needs >= {PROBE_MIN_SPEEDUP}x)",
        round(speedup, 3),
    )
