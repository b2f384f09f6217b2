"""``metarelabel bench --seed-batch 1,2,5,10``: S runs with batched gradient steps against S runs one by one.

For each S, in one process and with the same thread count, two groups of S trainers of one config (seeds
0..S-1) are built and given one iteration of collection. Then blocks of gradient steps alternate between the
sequential group (each run's plain :meth:`~metarelabel.train.Trainer.train_step`) and the batched group (every
run's :meth:`~metarelabel.train.Trainer.sample_step`, one
:meth:`~metarelabel.agents.seed_batch.SeedBatchedPearl.update`, every run's
:meth:`~metarelabel.train.Trainer.record_step`), so that both see the same machine load; the median block gives
the time per step of the S runs.

A seed-iteration is one run's iteration: its collection (measured: one iteration of collection of one run; the
same code in both groups) plus ``num_train_steps_per_itr`` gradient steps. ``seed_iterations_per_s`` is S
divided by the time of one iteration of all S runs. The evaluation, every ``eval.every`` iterations and the same
code in both groups, is left out. ``--seed-batch-overrides`` change the batched group only (``agent.precision=bf16``
measures batched bf16 runs against the plain fp32 runs one by one, side by side).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import torch

from metarelabel.config.presets import apply_overrides, make_config
from metarelabel.config.schema import ConfigError
from metarelabel.config.validate import validate


def bench_seed_batch_size(
    n_runs: int,
    family: str,
    preset: str,
    steps: int,
    blocks: int,
    threads: int,
    overrides: dict[str, str],
    batched_overrides: dict[str, str] | None = None,
) -> dict[str, Any]:
    """Measure one S in this process (see the module docstring); ``batched_overrides`` apply to the batched
    group only (e.g. ``agent.precision=bf16`` against the plain fp32 runs one by one)."""
    from metarelabel.agents.seed_batch import SeedBatchedPearl
    from metarelabel.train import Trainer

    torch.set_num_threads(threads)
    base = apply_overrides(make_config(family, preset=preset), {**overrides, "num_threads": str(threads)})
    cfgs = [validate(apply_overrides(base, {"seed": str(s)})) for s in range(n_runs)]
    bat_cfgs = [validate(apply_overrides(c, batched_overrides or {})) for c in cfgs]
    seq = [Trainer.create(c, validated=True) for c in cfgs]
    bat = [Trainer.create(c, validated=True) for c in bat_cfgs]
    collect = []
    for tr in (*seq, *bat):
        tr.collect_iteration()  # the initial pool and iteration 0's collection
        tr.iteration = 1
    for tr in seq:
        t = time.perf_counter()
        tr.collect_iteration()
        collect.append(time.perf_counter() - t)
    step = SeedBatchedPearl([tr.agent for tr in bat])

    def sequential() -> None:
        for tr in seq:
            tr.train_step()

    def batched() -> None:
        samples = [tr.sample_step() for tr in bat]
        infos = step.update([s[2] for s in samples], [tr.rngs.train for tr in bat])
        for tr, (batch, diag, _), info in zip(bat, samples, infos, strict=True):
            tr.record_step(batch, diag, info)

    for f in (sequential, batched):  # warm-up
        for _ in range(2):
            f()
    dev = seq[0].device
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    times: dict[str, list[float]] = {"sequential": [], "batched": []}
    for _ in range(blocks):
        for name, f in (("sequential", sequential), ("batched", batched)):
            sync()
            t = time.perf_counter()
            for _ in range(steps):
                f()
            sync()
            times[name].append((time.perf_counter() - t) / steps)
    n_steps = cfgs[0].collect.num_train_steps_per_itr
    collect_s = statistics.median(collect)
    out: dict[str, Any] = {"runs": n_runs, "device": str(dev), "collect_s_per_run_iteration": collect_s}
    for name, ts in times.items():
        step_s = statistics.median(ts)
        iteration_s = n_runs * collect_s + n_steps * step_s
        out[name] = {
            "step_of_all_runs_s": step_s,
            "step_per_run_s": step_s / n_runs,
            "seed_iterations_per_s": n_runs / iteration_s,
        }
    out["speedup_seed_iterations"] = (
        out["batched"]["seed_iterations_per_s"] / out["sequential"]["seed_iterations_per_s"]
    )
    out["speedup_gradient_steps"] = out["sequential"]["step_of_all_runs_s"] / out["batched"]["step_of_all_runs_s"]
    return out


def run_seed_bench(
    sizes: list[int],
    family: str = "point-robot",
    preset: str = "fast",
    steps: int = 20,
    blocks: int = 5,
    threads: int = 1,
    overrides: dict[str, str] | None = None,
    device: str = "cpu",
    batched_overrides: dict[str, str] | None = None,
) -> dict[str, Any]:
    """:func:`bench_seed_batch_size` for each S, each in a fresh subprocess."""
    if not sizes or any(s < 1 for s in sizes):
        raise ConfigError(f"--seed-batch needs run counts >= 1, got {sizes}")
    overrides = {**(overrides or {}), "device": device}
    cfg = validate(apply_overrides(make_config(family, preset=preset), {**overrides, **(batched_overrides or {})}))
    from metarelabel.experiments.bench import run_json
    from metarelabel.train import seed_batchable

    why = seed_batchable(cfg)
    if why is not None:
        raise ConfigError(f"--seed-batch: {why}")
    results = []
    for s in sizes:
        code = (
            "import json; from metarelabel.experiments.bench_seeds import bench_seed_batch_size; "
            f"print(json.dumps(bench_seed_batch_size({s}, {family!r}, {preset!r}, {steps}, {blocks}, {threads}, "
            f"{overrides!r}, {batched_overrides or {}!r})))"
        )
        results.append(run_json(code, f"seed-batch benchmark with S={s}"))
    return {
        "family": family,
        "preset": preset,
        "threads": threads,
        "overrides": overrides,
        "batched_overrides": batched_overrides or {},
        "steps_per_block": steps,
        "blocks": blocks,
        "results": results,
    }
