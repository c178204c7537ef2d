"""Paired A/B of what a run does after its SH bands are judged (e.g. whether the validation views then join
training), for any preset.

Whole runs differ by ±0.3 dB on fox from their own noise, so stage 1 trains once and copies its state right
after the SH pruning (`sh_prune_at`); each branch resumes from that copy with its own options and trains the
rest of the budget. Every branch therefore shares the same model, the same pruning and the same validation
views up to the branch point.

    python branch_ab.py OUT DATASET PRESET base '{"max_seconds": 270, ...}'       # stage 1 (OUT/branch.pt)
    python branch_ab.py OUT DATASET PRESET NAME '{"max_seconds": 270, ..., "val_rejoin_at": 0.8}'  # a branch
    python branch_ab.py OUT --summary                                              # OUT/branch-ab.json

A branch must repeat stage 1's options (the config is not in the checkpoint) and changes only what happens
from the branch point. The code under test is whatever `worker` imports (ROOT, default: this checkout). Run
one at a time, with nothing else on the machine: budgets are wall seconds. Meshes are not exported."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from refine_ab import reconstruct_run, summary_rows, write_summary  # noqa: E402  (ROOT, OMP_WAIT_POLICY too)


def _stage1(T, out: Path) -> None:
    """Patches the trainer to copy its state as soon as the SH bands are pruned."""
    prune_sh = T.Trainer.prune_sh

    def prune_sh_keeping_state(self):
        prune_sh(self)
        if not (out / "branch.pt").exists():
            self.checkpoint()
            shutil.copy(self.out_dir / "model" / T.CKPT, out / "branch.pt")
            print(f"branch point: step {self.step}, {self.elapsed:.1f} s, {self.n} gaussians, "
                  f"SH {self.sh_pruning}", flush=True)

    T.Trainer.prune_sh = prune_sh_keeping_state


def summary(out: Path) -> None:
    rows = summary_rows(out, lambda x: {"val_views": x.get("val_views"), "val_rejoined": x.get("val_rejoined"),
                                        "views": {v["name"]: round(v["psnr"], 3) for v in x.get("views", [])}})
    write_summary(out / "branch-ab.json", rows)
    for r in rows:
        print(f'{r["branch"]:>20} {r["psnr"]:.3f} dB {r["train_seconds"]:.0f} s {r["steps"]} steps '
              f'{r["model_bytes"] / 1e6:.1f} MB SH {r["sh_degree"]}')


def main() -> None:
    out = Path(sys.argv[1])
    if sys.argv[2] == "--summary":
        return summary(out)
    ds, preset, name = sys.argv[2], sys.argv[3], sys.argv[4]
    opts = json.loads(sys.argv[5]) if len(sys.argv) > 5 else {}
    opts.setdefault("export_mesh", False)
    from worker.gaussians import trainer as T

    out.mkdir(parents=True, exist_ok=True)
    run = out / name
    if run.exists():
        shutil.rmtree(run)
    if name == "base":
        (out / "branch.pt").unlink(missing_ok=True)
        _stage1(T, out)
    else:
        if not (out / "branch.pt").exists():
            sys.exit(f"{out / 'branch.pt'} is missing: run stage 1 (NAME base) first")
        (run / "model").mkdir(parents=True)
        shutil.copy(out / "branch.pt", run / "model" / T.CKPT)
    x = reconstruct_run(out, ds, preset, run, opts)
    print(name, f'{x["psnr"]:.3f} dB', x["train_seconds"], "s", x["steps"], "steps", x["model_bytes"], "B",
          "rejoined", x.get("val_rejoined"), flush=True)


if __name__ == "__main__":
    main()
