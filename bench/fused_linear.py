"""One hidden layer of h's ensemble in fp32: ``baddbmm`` + in-place SiLU against oneDNN's fused kernel.

The planning-cost issue asks for bias, activation and normalisation fused into fewer
passes.  oneDNN (``torch.ops.mkldnn._linear_pointwise``) applies bias and activation to
the accumulator inside the matmul, so the output is written once instead of three times
(bias broadcast, matmul, activation).  The planner already uses it for bf16 on AMX CPUs,
where those passes cost as much as the matmul; this measures whether it pays in fp32 too,
at the row counts the two planner presets push through one member (study: 80-400 rows,
reference: 2,000-4,000).  oneDNN's linear is 2-D, so the ensemble becomes one call per
member.  Everything is timed in the same process, with a plain 512^3 matmul as the
same-run baseline.

    python bench/fused_linear.py [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch
import torch.nn.functional as F

from casrl.device import cpu_flags  # the ISA flags every bench prints

#: (members, rows per member, in, out): the reference's hidden layer at 4,000 and 2,000 rows,
#: the study's at 80 and 400, and the reference's narrow first layer (state + action in)
SHAPES = [(5, 4000, 128, 128), (5, 2000, 128, 128), (5, 400, 128, 128), (5, 80, 128, 128), (5, 4000, 10, 128)]


def best_ms(fn, calls: int = 30, rounds: int = 5) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls)
    return 1000 * min(times)


def layer(members: int, rows: int, d_in: int, d_out: int) -> dict:
    x = torch.randn(members, rows, d_in)
    w = torch.randn(members, d_out, d_in) / d_in**0.5
    b = torch.randn(members, 1, d_out)
    w_t = w.transpose(1, 2)  # (E, in, out) view of (E, out, in) memory, as PlanningEnsemble lays it out
    per_w = [w[e].contiguous() for e in range(members)]
    per_b = [b[e, 0].contiguous() for e in range(members)]
    xs = x.unbind(0)

    def eager() -> torch.Tensor:
        h = torch.baddbmm(b, x, w_t)
        return F.silu(h, inplace=True)

    def fused() -> list[torch.Tensor]:
        return [torch.ops.mkldnn._linear_pointwise(xs[e], per_w[e], per_b[e], "swish", [], "") for e in range(members)]

    diff = float((eager() - torch.stack(fused())).abs().max())
    flops = 2 * members * rows * d_in * d_out
    t_eager, t_fused = best_ms(eager), best_ms(fused)
    return {"shape": [members, rows, d_in, d_out], "eager_ms": round(t_eager, 4), "fused_ms": round(t_fused, 4),
            "eager_gflops": round(flops / t_eager / 1e6, 1), "fused_gflops": round(flops / t_fused / 1e6, 1),
            "speedup": round(t_eager / t_fused, 3), "max_abs_diff": diff}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"machine: {platform.machine()}, os.cpu_count()={os.cpu_count()}, torch {torch.__version__}, threads={args.threads}")
    print(f"cpu flags: {' '.join(cpu_flags())}")
    a, b = torch.randn(512, 512), torch.randn(512, 512)
    mm = 2 * 512**3 / best_ms(lambda: a @ b) / 1e6
    print(f"same-run fp32 matmul: {mm:.1f} GFLOP/s")
    results = []
    for shape in SHAPES:
        r = layer(*shape)
        r["eager_fraction_of_matmul"] = round(r["eager_gflops"] / mm, 3)
        results.append(r)
        print(r)
    print(json.dumps({"benchmark": "fused_linear", "cpu_flags": cpu_flags(), "threads": args.threads,
                      "matmul_gflops": round(mm, 1), "results": results}))


if __name__ == "__main__":
    main()
