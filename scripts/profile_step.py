"""Where the time of one PEARL gradient step goes (docs/performance.md), as JSON.

    .venv/bin/python scripts/profile_step.py [--preset paper] [--steps 5] [key=value ...]

Fills the buffers with one real collection, warms up, then runs ``--steps`` gradient steps under
``torch.profiler`` on 1 thread and groups the self CPU time of every aten op into: matmuls (mm, addmm, bmm,
baddbmm), ReLU forward and backward, copies, reductions (bias gradients), optimizer, and the rest.
``--compile`` also times the same steps with the update wrapped in ``torch.compile`` (eager vs compiled median).
``--matmul-floor`` replays the step's own matmul calls alone (same ops, shapes and count, on fresh contiguous
tensors), interleaved with full steps: the time no fusion of the other ops can go below (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch
from torch.profiler import ProfilerActivity, profile

from metarelabel import apply_overrides, make_config, validate
from metarelabel.config import parse_override_args
from metarelabel.train import Trainer

GROUPS = {
    "matmul": ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"),
    "relu_forward": ("aten::clamp_min", "aten::relu", "aten::relu_", "aten::clamp_min_"),
    "relu_backward": ("aten::threshold_backward",),
    "copy": ("aten::copy_",),
    "reduction": ("aten::sum",),
    "optimizer": ("aten::_fused_adam_", "aten::_foreach_lerp_"),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="point-robot")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--compile", action="store_true", help="also time the update under torch.compile")
    ap.add_argument("--matmul-floor", action="store_true", help="also time the step's matmuls alone")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    over = {**parse_override_args(args.overrides), "device": "cpu", "num_threads": "1", "tensorboard": "false"}
    cfg = validate(apply_overrides(make_config(args.family, preset=args.preset), over))
    tr = Trainer.create(cfg, validated=True)
    tr.collect_iteration()
    tr.iteration = 1
    tr.train_steps(3)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=args.matmul_floor) as prof:
        tr.train_steps(args.steps)
    self_us: dict[str, float] = {}
    for ev in prof.key_averages():
        if ev.key.startswith("aten::"):
            self_us[ev.key] = self_us.get(ev.key, 0.0) + ev.self_cpu_time_total
    total = sum(self_us.values())
    shares = {g: sum(self_us.get(op, 0.0) for op in ops) / total for g, ops in GROUPS.items()}
    shares["other"] = 1.0 - sum(shares.values())
    top_other = sorted(
        ((k, v) for k, v in self_us.items() if not any(k in ops for ops in GROUPS.values())), key=lambda kv: -kv[1]
    )[:5]
    out = {
        "preset": args.preset,
        "overrides": args.overrides,
        "ms_per_step_in_aten_ops": total / args.steps / 1e3,
        "share_of_aten_time": {k: round(v, 4) for k, v in shares.items()},
        "largest_other_ops_ms_per_step": {k: round(v / args.steps / 1e3, 2) for k, v in top_other},
    }
    if args.matmul_floor:
        out.update(_matmul_floor(tr, prof, args.steps))
    if args.compile:
        out["eager_s_per_step_median"] = _median_step(tr, args.steps)
        tr.agent._update = torch.compile(tr.agent._update)  # type: ignore[method-assign]
        tr.train_steps(3)  # compiles (and recompiles once for the second call's guards)
        out["compiled_s_per_step_median"] = _median_step(tr, args.steps)
    print(json.dumps(out, indent=2))
    return 0


def _matmul_floor(tr: Trainer, prof: profile, n_steps: int, rounds: int = 30) -> dict[str, float]:
    """Median time of the profiled steps' matmuls replayed alone against the median full step, interleaved."""
    ops = {"aten::mm": torch.mm, "aten::bmm": torch.bmm, "aten::addmm": torch.addmm, "aten::baddbmm": torch.baddbmm}
    calls = [(ev.name, ev.input_shapes) for ev in prof.events() if ev.name in ops]
    n_args = {"aten::mm": 2, "aten::bmm": 2, "aten::addmm": 3, "aten::baddbmm": 3}
    replay = [(ops[name], [torch.randn(s) for s in shapes[: n_args[name]]]) for name, shapes in calls]
    per_step = len(replay) / n_steps

    def matmuls() -> None:
        for fn, a in replay:
            fn(*a)

    step_t, mm_t = [], []
    for _ in range(rounds):
        t = time.perf_counter()
        tr.train_steps(1)
        step_t.append(time.perf_counter() - t)
        t = time.perf_counter()
        matmuls()
        mm_t.append((time.perf_counter() - t) / n_steps)
    step, mm = statistics.median(step_t), statistics.median(mm_t)
    return {
        "matmul_calls_per_step": per_step,
        "step_s_median": step,
        "matmuls_alone_s_per_step_median": mm,
        "matmul_share_of_step": mm / step,
        "max_speedup_if_all_else_were_free": step / mm,
    }


def _median_step(tr: Trainer, n: int) -> float:
    times = []
    for _ in range(n):
        t = time.perf_counter()
        tr.train_steps(1)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


if __name__ == "__main__":
    sys.exit(main())
