"""Scaling table of the PEARL gradient step (docs/performance.md): one ``metarelabel bench`` per setting.

    .venv/bin/python scripts/bench_scaling.py > scaling.md

Each row changes one knob of the ``paper`` sparse point-robot preset; 1 thread, median of 8 timed steps.
"""

from __future__ import annotations

import sys

from metarelabel.experiments.bench import run_bench

ROWS: list[tuple[str, dict[str, str]]] = [
    ("paper preset (16 tasks x 256 RL + 1024 ctx, 300x3)", {}),
    ("meta_batch 4", {"collect.meta_batch": "4"}),
    ("meta_batch 8", {"collect.meta_batch": "8"}),
    ("meta_batch 32", {"collect.meta_batch": "32"}),
    ("batch_size 128", {"collect.batch_size": "128"}),
    ("batch_size 512", {"collect.batch_size": "512"}),
    ("context 256", {"collect.embedding_batch_size": "256"}),
    ("context 4096", {"collect.embedding_batch_size": "4096"}),
    ("train tasks 20", {"env.n_train_tasks": "20", "env.n_test_tasks": "20"}),
    ("train tasks 320", {"env.n_train_tasks": "320", "env.n_test_tasks": "20"}),
    ("net 128x3", {"agent.net_size": "128"}),
    ("net 600x3", {"agent.net_size": "600"}),
]


def main() -> int:
    print("| setting | s / grad step | GFLOP / step | GFLOP/s | % of matmul rate | sampling ms |")
    print("|---|---|---|---|---|---|")
    for label, overrides in ROWS:
        (r,) = run_bench(["paper"], steps=8, envs=False, overrides=overrides)["results"]
        print(
            f"| {label} | {r['grad_step_s_median']:.3f} | {r['gflop_per_grad_step']:.1f} | {r['achieved_gflops']:.0f} "
            f"| {100 * r['fraction_of_matmul_rate']:.0f}% | {r['sample_ms_per_step']:.2f} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
