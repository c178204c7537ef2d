"""NeRF kernels (hash-grid encoding, MLPs) of two source trees, interleaved in one process (min over repetitions).

    python docs/benchmarks/kernels/nerf_ab.py --roots /path/a,/path/b [--reps 6] [--threads 2] [--out F.json]

Each root's worker/nerf/csrc/nerf_cpu.cpp is built (cached by its source) and loaded side by side; every
repetition times each root in turn on the same inputs, so a noisy shared machine slows both alike, and the
minimum is reported. Inputs: 262,144 points, either along 2,048 rays of 128 samples ("coherent", as a render
queries the field) or uniform in the cube ("random"), on tables of 2^12 (inside L2), 2^17 (auto's lego) and
2^19 (balanced) rows per level, 16 levels up to resolution 700; the MLPs are the fields' (32 -> 64 -> 16,
32 -> 64 -> 64 -> 3). The outputs of the roots are compared too (max abs difference, relative for the MLPs).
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

from worker import native  # noqa: E402


def load(root: Path):
    src = root / "worker/nerf/csrc/nerf_cpu.cpp"
    cflags = ["-O3", "-fopenmp", *native.march_flags(), "-DNDEBUG"]
    digest = native.build_digest([src], cflags)
    cache = Path.home() / ".cache" / "photofield" / "torch_ext" / f"nerf_ab_{digest}"
    return native.build_extension(f"photofield_nerf_ab_{digest}", [src], cache, extra_cflags=cflags,
                                  extra_ldflags=["-fopenmp"])


def _time(mods, fn, reps: int) -> list[float]:
    for m in mods:
        fn(m)  # warm-up
    best = [float("inf")] * len(mods)
    for _ in range(reps):
        for i, m in enumerate(mods):
            t0 = time.perf_counter()
            fn(m)
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def _diff(a, b, relative: bool) -> float:
    a = a if isinstance(a, (list, tuple)) else [a]
    b = b if isinstance(b, (list, tuple)) else [b]
    out = 0.0
    for x, y in zip(a, b, strict=True):
        d = (x - y).abs().max().item()
        out = max(out, d / (x.abs().max().item() + 1e-12) if relative else d)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--roots", required=True)
    ap.add_argument("--reps", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    from worker.nerf.field import NerfField, level_layout

    roots = [Path(r) for r in a.roots.split(",")]
    mods = [load(r) for r in roots]
    for m in mods:
        m.set_threads(a.threads)
    torch.set_num_threads(a.threads)
    g = torch.Generator().manual_seed(0)
    n = 1 << 18
    o = torch.rand(2048, 3, generator=g) * 0.2 + 0.1
    d = torch.nn.functional.normalize(torch.rand(2048, 3, generator=g) + 0.5, dim=1)
    t = torch.linspace(0, 0.6, 128)
    points = {"coherent": (o[:, None] + t[None, :, None] * d[:, None]).reshape(-1, 3).clamp(0, 1).contiguous(),
              "random": torch.rand(n, 3, generator=g)}
    rows = []

    def row(kernel: str, best: list[float], diff: float, **kw) -> None:
        r = {"kernel": kernel, **kw, "ms": [round(b * 1e3, 2) for b in best],
             "m_points_per_s": [round(n / b / 1e6, 3) for b in best], "max_diff": diff}
        rows.append(r)
        print(json.dumps(r))

    for log2 in (12, 17, 19):
        res, offs = level_layout(16, log2, 16, 700)
        table = torch.randn(offs[-1], 2, generator=g) * 1e-2
        ot, rt = torch.tensor(offs), torch.tensor(res)
        for name, x in points.items():
            def fwd(m, x=x, table=table, ot=ot, rt=rt):
                return m.hash_encode_fwd(x, table, ot, rt)

            outs = [fwd(m) for m in mods]
            row("hash_encode_fwd", _time(mods, fwd, a.reps), _diff(outs[0], outs[-1], False), table_log2=log2,
                points=name)
            gout = torch.randn(n, 32, generator=g)
            gout[::7] = 0  # rays that terminated: rows the backward skips
            def bwd(m, x=x, gout=gout, rows=offs[-1], ot=ot, rt=rt):
                return m.hash_encode_bwd(x, gout, rows, ot, rt)

            outs = [bwd(m) for m in mods]
            row("hash_encode_bwd", _time(mods, bwd, a.reps), _diff(outs[0], outs[-1], False), table_log2=log2,
                points=name)
    f = NerfField(16, 17, 16, 700, 64, color_layers=2)
    w = [p.detach().contiguous() for p in f.weights()]
    enc = torch.randn(n, 32, generator=g) * 0.1
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
    gs, gr = torch.randn(n, generator=g), torch.randn(n, 3, generator=g)
    for kernel, fn in (("mlp_density", lambda m: m.mlp_density(enc, w[0], w[1])),
                       ("mlp_fwd", lambda m: m.mlp_fwd(enc, dirs, w)),
                       ("mlp_bwd", lambda m: m.mlp_bwd(enc, dirs, w, gs, gr))):
        outs = [fn(m) for m in mods]
        row(kernel, _time(mods, fn, a.reps), _diff(outs[0], outs[-1], True))
    if a.out:
        from worker.bench.common import machine_info

        a.out.write_text(json.dumps({"roots": [str(r) for r in roots], "threads": a.threads, "reps": a.reps,
                                     "machine": machine_info(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
