"""Where the time of one PEARL gradient step goes (docs/performance.md), as JSON.

    .venv/bin/python scripts/profile_step.py [--preset paper] [--steps 5] [key=value ...]

Fills the buffers with one real collection, warms up, then runs ``--steps`` gradient steps under
``torch.profiler`` on 1 thread and groups the self CPU time of every aten op into: matmuls (mm, addmm, bmm,
baddbmm), ReLU forward and backward, copies, reductions (bias gradients), optimizer, and the rest.
``--compile`` also times the same steps with the update wrapped in ``torch.compile`` (eager vs compiled median).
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
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    over = {**parse_override_args(args.overrides), "device": "cpu", "num_threads": "1", "tensorboard": "false"}
    cfg = validate(apply_overrides(make_config(args.family, preset=args.preset), over))
    tr = Trainer.create(cfg, validated=True)
    tr.collect_iteration()
    tr.iteration = 1
    tr.train_steps(3)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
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
    if args.compile:
        out["eager_s_per_step_median"] = _median_step(tr, args.steps)
        tr.agent._update = torch.compile(tr.agent._update)  # type: ignore[method-assign]
        tr.train_steps(3)  # compiles (and recompiles once for the second call's guards)
        out["compiled_s_per_step_median"] = _median_step(tr, args.steps)
    print(json.dumps(out, indent=2))
    return 0


def _median_step(tr: Trainer, n: int) -> float:
    times = []
    for _ in range(n):
        t = time.perf_counter()
        tr.train_steps(1)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


if __name__ == "__main__":
    sys.exit(main())
