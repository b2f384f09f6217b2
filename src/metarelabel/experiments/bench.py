"""``metarelabel bench``: speed and memory of the PEARL pipeline, printed as JSON.

Each preset is measured in a fresh subprocess (so its peak RSS is its own): buffers are filled by the real
collection code, then it times gradient steps, one iteration's collection, and one full evaluation, and counts the
FLOPs of a gradient step with ``torch.utils.flop_counter``. A matmul of the shape that dominates the ``paper`` step
(``4096x300 @ 300x300``) is timed in the same process as the rate to compare against.
"""

from __future__ import annotations

import json
import platform
import resource
import statistics
import subprocess
import sys
import time
from typing import Any

import torch

from metarelabel.config.presets import apply_overrides, make_config
from metarelabel.config.schema import ConfigError
from metarelabel.config.validate import validate


def matmul_gflops(
    threads: int,
    device: torch.device,
    repeats: int = 50,
    dtype: torch.dtype = torch.float32,
    shape: tuple[int, int, int] = (4096, 300, 300),
) -> float:
    """Best-of-5 rate of ``m x k @ k x n`` (``shape = (m, k, n)``, default ``4096x300 @ 300x300``) in GFLOP/s."""
    torch.set_num_threads(threads)
    m, k, n = shape
    a = torch.randn(m, k, device=device, dtype=dtype)
    b = torch.randn(k, n, device=device, dtype=dtype)
    flops = 2 * m * k * n * repeats
    best = float("inf")
    for _ in range(5):
        _sync(device)
        t = time.perf_counter()
        for _ in range(repeats):
            a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t)
    return flops / best / 1e9


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_preset(
    family: str, preset: str, steps: int, threads: int, device_name: str, overrides: dict[str, str] | None = None
) -> dict[str, Any]:
    """Measure one preset (with optional config overrides) in this process (see the module docstring)."""
    from torch.utils.flop_counter import FlopCounterMode

    from metarelabel.agents.pearl import native_bf16
    from metarelabel.train import Trainer

    cfg = make_config(family, preset=preset)
    cfg = validate(apply_overrides(cfg, {**(overrides or {}), "num_threads": str(threads), "device": device_name}))
    torch.set_num_threads(threads)
    tr = Trainer.create(cfg, validated=True)
    dev = tr.device
    c = cfg.collect

    t = time.perf_counter()
    steps_before = tr.env_steps
    tr.collect_iteration()  # iteration 0: initial pool + one iteration's collection
    first_collect_s = time.perf_counter() - t
    tr.iteration = 1
    t = time.perf_counter()
    steps_before = tr.env_steps
    tr.collect_iteration()
    collect_s = time.perf_counter() - t
    collect_steps = tr.env_steps - steps_before

    # gradient steps: warm up, then time each step
    tr.train_steps(2)
    per_step = []
    for _ in range(steps):
        _sync(dev)
        t = time.perf_counter()
        tr.train_steps(1)
        _sync(dev)
        per_step.append(time.perf_counter() - t)
    step_s = statistics.median(per_step)

    # sampling alone (buffers -> device), the part of a step that is not the update
    t = time.perf_counter()
    for _ in range(steps):
        ids = tr.rngs.sample.integers(0, tr.split.train.shape[0], size=c.meta_batch)
        tr.rl_buffer.sample(ids, c.batch_size, tr.rngs.sample, "dense").to_torch(dev)
        tr.enc_buffer.sample_context(ids, c.embedding_batch_size, tr.rngs.sample, "dense").to_torch(dev)
    sample_ms = (time.perf_counter() - t) / steps * 1e3

    with FlopCounterMode(display=False) as fc:
        tr.train_steps(1)
    flops = fc.get_total_flops()

    t = time.perf_counter()
    tr.evaluate()
    eval_s = time.perf_counter() - t
    n_eval_steps = (
        (tr.split.test.shape[0] + (cfg.eval.n_train_tasks or tr.split.test.shape[0]))
        * cfg.eval.num_evals
        * -(-cfg.eval.num_steps_per_eval // tr.family.horizon)
        * tr.family.horizon
    )
    choice = getattr(tr.agent, "precision_choice", None)  # agent.precision resolved (auto: agents/precision.py)
    precision = choice.chosen if choice is not None else cfg.agent.precision
    bf16 = precision == "bf16"
    dtype = torch.bfloat16 if bf16 else torch.float32
    mm = matmul_gflops(threads, dev, dtype=dtype)
    # the step's own dominant shape: one hidden layer of the RL networks on the flattened RL batch
    rows, width = c.meta_batch * c.batch_size, cfg.agent.net_size
    mm_step = matmul_gflops(
        threads, dev, repeats=max(5, int(2e9 / (2 * rows * width * width))), dtype=dtype, shape=(rows, width, width)
    )
    iteration_s = collect_s + c.num_train_steps_per_itr * step_s + eval_s / cfg.eval.every
    return {
        "preset": preset,
        "family": family,
        "overrides": overrides or {},
        "device": str(dev),
        "threads": threads,
        "meta_batch": c.meta_batch,
        "batch_size": c.batch_size,
        "embedding_batch_size": c.embedding_batch_size,
        "net": f"{cfg.agent.net_size}x{cfg.agent.n_layers}",
        "precision": precision,
        "precision_requested": cfg.agent.precision,
        "precision_reason": None if choice is None else choice.reason,
        "native_bf16": native_bf16(dev),
        "grad_step_s_median": step_s,
        "grad_step_s_min": min(per_step),
        "grad_steps_per_s": 1.0 / step_s,
        "sample_ms_per_step": sample_ms,
        "gflop_per_grad_step": flops / 1e9,
        "achieved_gflops": flops / 1e9 / step_s,
        "matmul_gflops": mm,
        "matmul_dtype": "bf16" if bf16 else "fp32",
        "fraction_of_matmul_rate": flops / 1e9 / step_s / mm,
        "matmul_step_shape": f"{rows}x{width} @ {width}x{width}",
        "matmul_gflops_step_shape": mm_step,
        "fraction_of_step_shape_matmul_rate": flops / 1e9 / step_s / mm_step,
        "collect_env_steps": collect_steps,
        "collect_s": collect_s,
        "collect_env_steps_per_s": collect_steps / collect_s,
        "initial_collect_s": first_collect_s,
        "eval_s": eval_s,
        "eval_env_steps": n_eval_steps,
        "eval_env_steps_per_s": n_eval_steps / eval_s,
        "iteration_s_estimate": iteration_s,
        "collect_and_eval_share_of_iteration": (collect_s + eval_s / cfg.eval.every) / iteration_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def compare_steps(
    family: str,
    preset: str,
    variants: list[dict[str, str]],
    steps: int,
    threads: int,
    device_name: str,
    overrides: dict[str, str] | None = None,
) -> dict[str, Any]:
    """Gradient steps of several variants of one preset, interleaved in this process (``bench --compare``).

    One trainer per variant (``overrides`` plus the variant's own; the first variant is the baseline), all with the
    same seed, so their buffers hold the same collected data. After a warm-up, each round times one step of every
    variant in turn, so that a change of the machine's load hits all variants alike. Reports each variant's median
    and minimum step time, the ratio of medians to the baseline, and the median over rounds of the per-round ratio
    (baseline time / variant time of the same round), the figure least moved by load that drifts between rounds.
    """
    from metarelabel.train import Trainer

    torch.set_num_threads(threads)
    trainers = []
    for v in variants:
        cfg = make_config(family, preset=preset)
        over = {**(overrides or {}), **v, "num_threads": str(threads), "device": device_name}
        cfg = validate(apply_overrides(cfg, over))
        tr = Trainer.create(cfg, validated=True)
        tr.collect_iteration()
        tr.iteration = 1
        tr.collect_iteration()
        tr.train_steps(3)
        trainers.append(tr)
    dev = trainers[0].device
    times: list[list[float]] = [[] for _ in trainers]
    for _ in range(steps):
        for i, tr in enumerate(trainers):
            _sync(dev)
            t = time.perf_counter()
            tr.train_steps(1)
            _sync(dev)
            times[i].append(time.perf_counter() - t)
    base = statistics.median(times[0])
    out = []
    for v, tr, ts in zip(variants, trainers, times, strict=True):
        choice = getattr(tr.agent, "precision_choice", None)
        out.append(
            {
                "overrides": v,
                "precision": choice.chosen if choice is not None else tr.cfg.agent.precision,
                "grad_step_s_median": statistics.median(ts),
                "grad_step_s_min": min(ts),
                "speedup_vs_first_median": base / statistics.median(ts),
                "paired_speedup_vs_first_median": statistics.median(b / x for b, x in zip(times[0], ts, strict=True)),
            }
        )
    return {
        "preset": preset,
        "family": family,
        "device": str(dev),
        "threads": threads,
        "rounds": steps,
        "variants": out,
    }


def machine() -> dict[str, Any]:
    """Where the numbers come from: Python, torch build, the CPU's model and bf16 features, the GPU if any."""
    from metarelabel.agents.precision import cpu_capabilities, torch_build

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "platform": platform.platform(),
        "cpu_capabilities": cpu_capabilities(),
        "torch_build": torch_build(),
    }


def run_json(code: str, what: str) -> Any:
    """Run ``python -c code`` in a fresh process (its peak RSS its own) and parse the JSON of its last output line;
    RuntimeError naming ``what`` with the end of its stderr if it fails."""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{what} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run_bench(
    presets: list[str],
    family: str = "point-robot",
    steps: int = 10,
    threads: int = 1,
    device: str = "cpu",
    envs: bool = True,
    overrides: dict[str, str] | None = None,
    compare: list[dict[str, str]] | None = None,
) -> dict[str, Any]:
    """Run :func:`bench_preset` for each preset in its own subprocess and collect the results.

    With ``compare`` (variants of the config, each a dict of overrides), also run :func:`compare_steps` per preset
    in its own subprocess: the baseline (``overrides`` alone) and each variant, interleaved, under ``"compare"``.
    """
    for p in presets:  # validate names and overrides before spawning anything
        validate(apply_overrides(make_config(family, preset=p), overrides or {}))
        for v in compare or []:
            validate(apply_overrides(make_config(family, preset=p), {**(overrides or {}), **v}))
    if steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {steps}")
    results = []
    for p in presets:
        code = (
            "import json, sys; from metarelabel.experiments.bench import bench_preset; "
            f"print(json.dumps(bench_preset({family!r}, {p!r}, {steps}, {threads}, {device!r}, {overrides!r})))"
        )
        results.append(run_json(code, f"benchmark of preset {p!r}"))
    compared = []
    for p in presets if compare else []:
        variants = [{}, *(compare or [])]
        code = (
            "import json; from metarelabel.experiments.bench import compare_steps; "
            f"print(json.dumps(compare_steps({family!r}, {p!r}, {variants!r}, {steps}, {threads}, {device!r}, "
            f"{overrides!r})))"
        )
        compared.append(run_json(code, f"comparison on preset {p!r}"))
    env_rates = None
    if envs:  # env steps/s, random actions, B = 1 and B = 16, every MuJoCo family (metarelabel.experiments.bench_envs)
        proc = subprocess.run(
            [sys.executable, "-m", "metarelabel.experiments.bench_envs"], capture_output=True, text=True, check=False
        )
        if proc.returncode != 0:
            raise RuntimeError(f"env throughput benchmark failed:\n{proc.stderr[-2000:]}")
        env_rates = json.loads(proc.stdout)
    return {
        "env_steps_per_s": env_rates,
        "machine": machine(),
        "reference": {
            "oyster_paper_sparse_point_robot_grad_step_s_1_thread": 0.515,
            "oyster_gflop_per_step": 41.97,
        },
        "results": results,
        **({"compare": compared} if compare else {}),
    }
