"""Why seed batching gains little on a CPU at the fast preset: one 9->64->64->1 MLP's forward and backward on N
rows, alone, five in a row, and five stacked into one batched matmul per layer (networks.linear with [S, out, in]
weights via torch.func.functional_call). Prints JSON: microseconds per call, best of 7 blocks, 1 thread.

    .venv/bin/python scripts/bench_stacked_mlp.py [N ...]      # default 128 256 512 1024 2048
"""

from __future__ import annotations

import json
import sys
import time

import torch
from torch.func import functional_call

from metarelabel.agents.networks import MLP


def best_us(f, n: int = 50) -> float:
    for _ in range(5):
        f()
    best = float("inf")
    for _ in range(7):
        t = time.perf_counter()
        for _ in range(n):
            f()
        best = min(best, (time.perf_counter() - t) / n)
    return best * 1e6


def main() -> None:
    torch.set_num_threads(1)
    sizes = [int(a) for a in sys.argv[1:]] or [128, 256, 512, 1024, 2048]
    s = 5
    nets = [MLP(9, 1, [64, 64], torch.Generator().manual_seed(i)) for i in range(s)]
    names = [k for k, _ in nets[0].named_parameters()]
    params = {k: torch.stack([dict(n.named_parameters())[k].detach() for n in nets]).requires_grad_() for k in names}
    out = []
    for n_rows in sizes:
        xs = [torch.randn(n_rows, 9) for _ in range(s)]
        xb = torch.stack(xs)

        def one(xs: list[torch.Tensor] = xs) -> None:
            nets[0](xs[0]).sum().backward()

        def in_a_row(xs: list[torch.Tensor] = xs) -> None:
            for net, x in zip(nets, xs, strict=True):
                net(x).sum().backward()

        def stacked(xb: torch.Tensor = xb) -> None:
            functional_call(nets[0], params, (xb,)).sum().backward()

        r = {"rows": n_rows, "one_us": best_us(one), "five_in_a_row_us": best_us(in_a_row)}
        r["five_stacked_us"] = best_us(stacked)
        r["stacked_speedup"] = r["five_in_a_row_us"] / r["five_stacked_us"]
        out.append(r)
    print(json.dumps({"torch": torch.__version__, "threads": 1, "results": out}, indent=2))


if __name__ == "__main__":
    main()
