"""One command for a GPU check: the bench and one short learning run on one device, written to one JSON file.

    python -m metarelabel.experiments.gpu_check                     # device=cuda, the defaults below
    python -m metarelabel.experiments.gpu_check --device cpu --out gpu_check.json --iterations 2   # the same on CPU

What it runs, on the device chosen once at the start (``--device``, resolved by ``utils.resolve_device``, so
``cuda`` without a GPU is a one-line error):

1. ``metarelabel bench`` of ``--presets`` (default ``fast,paper``) on the point robot, ``--bench-steps`` gradient
   steps each, in fp32, in fp32 with ``agent.fused=true``, with ``agent.compile=true`` (its entry
   holds the error instead where the device lacks the compiler torch.compile needs), with
   ``agent.precision=bf16`` where bf16 is native on the device, and with ``agent.precision=auto`` (to record what
   it resolves to there), one after the other in the same command (so they are side by side).
2. ``metarelabel bench --seed-batch`` on the device (``--seed-batch``, default ``1,2,5,10``): S runs' gradient
   steps as one batched step against the S runs one by one, the lever that should gain most on a GPU, where a
   ``fast`` step is bound by kernel launches.
3. One short learning run: PEARL on the dense point robot, ``fast`` preset, seed 0, ``--iterations`` iterations
   (default 10), into a temporary run directory; it records the wall time, the final test evaluation, the last
   progress row and the precision the agent ran in.

The JSON (``--out``, default ``gpu_check.json``) has ``command``, ``device``, ``machine`` (bench's record: CPU
features, torch build, GPU name), ``bench`` (one entry per variant: ``fp32``, ``fp32_fused``, ``fp32_compiled``,
``bf16``, ``auto``), ``seed_batch``, ``learning_run`` and ``elapsed_s``. Extra ``key=value`` arguments override the
learning run's config (e.g. to make it smaller).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from metarelabel.config.schema import ConfigError


def learning_run(device: str, iterations: int, overrides: dict[str, str], run_root: Path) -> dict[str, Any]:
    """Train PEARL on the dense point robot (``fast``) for ``iterations`` iterations on ``device``."""
    import torch

    from metarelabel.config.presets import apply_overrides, make_config
    from metarelabel.train import train

    over = {
        "collect.num_iterations": str(iterations),
        "eval.every": str(max(1, iterations)),
        "checkpoint_every": str(max(1, iterations)),
        "progress_bar": "false",
        "tensorboard": "false",
        "num_threads": "1",
        **overrides,
        "device": device,
    }
    cfg = apply_overrides(make_config("point-robot", preset="fast"), over)
    t = time.perf_counter()
    result = train(cfg, run_dir=run_root / "learning_run", quiet=True)
    wall = time.perf_counter() - t
    with (result.run_dir / "progress.csv").open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    meta = json.loads((result.run_dir / "meta.json").read_text(encoding="utf-8"))
    return {
        "config_overrides": over,
        "torch_threads": torch.get_num_threads(),
        "wall_s": wall,
        "iterations": len(rows),
        "agent_precision": meta.get("agent_precision"),
        "final_eval": result.final_eval,
        "last_progress_row": rows[-1] if rows else None,
    }


def run_check(
    device: str = "cuda",
    presets: tuple[str, ...] = ("fast", "paper"),
    bench_steps: int = 10,
    iterations: int = 10,
    overrides: dict[str, str] | None = None,
    seed_sizes: tuple[int, ...] = (1, 2, 5, 10),
) -> dict[str, Any]:
    """Everything the module docstring lists, as one dict (see there); ``seed_sizes``: the S of the seed-batch
    bench (``metarelabel bench --seed-batch``; empty: skipped)."""
    import torch

    from metarelabel.agents.fused import check_compile
    from metarelabel.agents.precision import native_bf16
    from metarelabel.experiments.bench import machine, run_bench
    from metarelabel.utils import resolve_device

    if bench_steps < 1 or iterations < 1:
        raise ConfigError(f"--bench-steps and --iterations must be >= 1, got {bench_steps} and {iterations}")
    dev = resolve_device(device)  # the one device decision; bench and the run get its name
    name = str(dev) if dev.type == "cuda" else "cpu"
    start = time.perf_counter()
    variants: dict[str, dict[str, str]] = {
        "fp32": {"agent.precision": "fp32"},
        "fp32_fused": {"agent.precision": "fp32", "agent.fused": "true"},
        "fp32_compiled": {"agent.precision": "fp32", "agent.compile": "true"},
    }
    if native_bf16(dev):
        variants["bf16"] = {"agent.precision": "bf16"}
    variants["auto"] = {"agent.precision": "auto"}
    bench: dict[str, Any] = {}
    for key, over in variants.items():
        if over.get("agent.compile") == "true":
            try:  # agent.compile without its compiler (C++ on a CPU, triton on a GPU): say so, bench the rest
                check_compile(dev)
            except ConfigError as e:
                bench[key] = {"error": str(e)}
                continue
        bench[key] = run_bench(list(presets), steps=bench_steps, device=name, envs=False, overrides=over)["results"]
    from metarelabel.experiments import bench_seeds

    seed_batch = None
    if seed_sizes:  # S runs' gradient steps batched against one by one: where a GPU should gain most
        seed_batch = bench_seeds.run_seed_bench(list(seed_sizes), steps=bench_steps, device=name)
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as tmp:
        run = learning_run(name, iterations, overrides or {}, Path(tmp))
    return {
        "command": sys.argv,
        "device": name,
        "cuda_available": torch.cuda.is_available(),
        "machine": machine(),
        "bench": bench,
        "seed_batch": seed_batch,
        "learning_run": run,
        "elapsed_s": time.perf_counter() - start,
    }


def main(argv: list[str] | None = None) -> int:
    from metarelabel.config import parse_override_args

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", help="cuda, cuda:N, cpu or auto (default cuda)")
    ap.add_argument("--out", type=Path, default=Path("gpu_check.json"))
    ap.add_argument("--presets", default="fast,paper", help="comma-separated bench presets")
    ap.add_argument("--bench-steps", type=int, default=10)
    ap.add_argument("--iterations", type=int, default=10, help="iterations of the learning run")
    ap.add_argument("--seed-batch", default="1,2,5,10", help="S of the seed-batch bench, comma-separated ('' skips)")
    ap.add_argument("overrides", nargs="*", help="key=value overrides of the learning run")
    args = ap.parse_args(argv)
    try:
        result = run_check(
            args.device,
            tuple(p for p in args.presets.split(",") if p),
            args.bench_steps,
            args.iterations,
            parse_override_args(args.overrides),
            tuple(int(x) for x in args.seed_batch.split(",") if x),
        )
    except (ConfigError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=str) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
