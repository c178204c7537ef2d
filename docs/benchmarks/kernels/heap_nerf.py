"""nerf balanced on the quick lego scene (20 views at 200×200) for 60 s, inside worker.native.heap_reuse or not:
the steps it makes. One process a mode (glibc's heap state is per process):

    python docs/benchmarks/kernels/heap_nerf.py on
    python docs/benchmarks/kernels/heap_nerf.py off
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

import worker.nerf as nerf  # noqa: E402
from worker.bench.nerf import _quick_scene  # noqa: E402
from worker.context import StageContext  # noqa: E402
from worker.native import heap_reuse  # noqa: E402


def main() -> None:
    mode = sys.argv[1] if len(sys.argv) > 1 else "on"
    torch.set_num_threads(2)
    scene = _quick_scene()
    out = tempfile.mkdtemp()
    ctx = StageContext(out_dir=out, threads=2, resume=False)
    opts = {"max_seconds": 60, "eval_every_seconds": 1000, "export_onnx": False, "onnx_render_check": False,
            "export_mesh": False}
    with heap_reuse() if mode == "on" else contextlib.nullcontext():
        m = nerf.train(scene, out, "balanced", opts, ctx)
    print(json.dumps({"mode": mode, "steps": m["steps"], "train_seconds": round(m["train_seconds"], 2),
                      "samples_per_second": round(m["samples_per_second"]), "n_params": m["n_params"],
                      "peak_rss_bytes": m["peak_rss_bytes"]}))


if __name__ == "__main__":
    main()
