"""The projection's backward (gaussians) and the hash grid's (nerf) with and without worker.native.heap_reuse
(median ms a call).

    python docs/benchmarks/kernels/heap.py [--counts 140000,397000] [--nerf-log2 19] [--reps 30] [--threads 2] [--out F]

Random gaussians in front of a 400×400 camera, SH degree 3: the backward returns ~59 floats a gaussian in six
tensors (95 MB at 397k), which a training step frees again once the optimizer has read them. Each round times
the default heap first, then heap_reuse; glibc's sliding mmap threshold is gone after the first heap_reuse
block (mallopt ends it), so the first round's default is the only one a fresh process sees.
The nerf row is the hash grid of the balanced preset (16 levels, 2^19 rows a level at most, lego's 1402 finest
resolution; 47 MB of gradient a call) for 65,536 sample points, about what a balanced step trains on.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from worker.gaussians import _ext  # noqa: E402
from worker.native import heap_reuse  # noqa: E402


def inputs(n: int):
    g = torch.Generator().manual_seed(0)
    means = (torch.rand(n, 3, generator=g) - 0.5) * 2
    params = (means, torch.randn(n, 4, generator=g), torch.full((n, 3), -4.0), torch.zeros(n),
              torch.rand(n, 1, 3, generator=g), torch.randn(n, 15, 3, generator=g) * 0.1, 3)
    vm = torch.eye(4)
    vm[2, 3] = 4.0
    cam = (vm, 500.0, 500.0, 200.0, 200.0, 400, 400, 0.01, 0.3)
    return params, cam


def median_ms(call, reps: int, setup=None) -> float:
    """call(setup()) -> what it allocated, freed at once, as a step frees its gradients after the optimizer
    (setup is not timed)."""
    ts = []
    for _ in range(reps):
        arg = setup() if setup else None
        t0 = time.perf_counter()
        out = call(arg)
        del out  # the free is timed too: unmapping is part of what the default heap costs
        ts.append(time.perf_counter() - t0)
    return 1e3 * sorted(ts)[len(ts) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="140000,397000")
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--nerf-log2", type=int, default=19, help="0: no nerf row")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(1)
    ext = _ext.load()
    ext.set_num_threads(a.threads)
    rows = []
    for n in (int(c) for c in a.counts.split(",")):
        params, cam = inputs(n)
        m2, cn, col, op, _, extents = ext.project_forward(*params, *cam)
        grads = [torch.randn_like(t) for t in (m2, cn, col, op)]

        args = (*params, *cam, col, op, extents, *grads)

        def backward(_, args=args):
            return ext.project_backward(*args)

        for r in range(a.rounds):
            default = median_ms(backward, a.reps)
            with heap_reuse() as ok:
                reuse = median_ms(backward, a.reps)
            rows.append({"gaussians": n, "round": r, "default_ms": round(default, 2), "heap_reuse_ms": round(reuse, 2),
                         "heap_reuse_active": ok, "threads": a.threads})
            print(json.dumps(rows[-1]))
    if a.nerf_log2:
        from worker.nerf import kernels
        from worker.nerf.field import NerfField

        kernels.set_threads(a.threads)
        field = NerfField(16, a.nerf_log2, 16, 1402)
        x = torch.rand(65536, 3, generator=torch.Generator().manual_seed(1))

        def encode():
            field.table.grad = None
            return field.encode(x)

        def nerf_backward(enc):
            enc.sum().backward()
            grad, field.table.grad = field.table.grad, None  # as zero_grad(set_to_none) frees it
            return grad

        for r in range(a.rounds):
            default = median_ms(nerf_backward, a.reps, encode)
            with heap_reuse() as ok:
                reuse = median_ms(nerf_backward, a.reps, encode)
            rows.append({"nerf_table_rows": int(field.table.shape[0]), "points": 65536, "round": r,
                         "default_ms": round(default, 2), "heap_reuse_ms": round(reuse, 2), "heap_reuse_active": ok,
                         "threads": a.threads})
            print(json.dumps(rows[-1]))
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
