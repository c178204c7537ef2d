"""Paired A/B of what `auto` does after its growth freezes (compaction, SH pruning, refinement).

A whole `auto` run cannot rank such changes: where growth freezes moves from run to run (fox on one machine:
143, 174, 198, 208, 230 and 259 s), and the final PSNR with it (±0.3 dB). So stage 1 trains `auto` once and
keeps its checkpoint at the start of refinement (and, with --precompact, the state just before compaction); each
branch resumes from that copy with its own options. Resumed with the same options, or with another view
order, branches agree within 0.01 dB on fox's SH 0-1 models (docs/benchmarks/suites/README.md, session 14);
with the SH bands kept, another view order moved a branch by up to 0.16 dB (session 15), so run two orders
(RESEED) there.

    python refine_ab.py OUT DATASET freeze                  # stage 1 (OUT/freeze.pt; --precompact: also
                                                            #   OUT/precompact.pt), trained on to its end
    python refine_ab.py OUT DATASET NAME '{"sh_prune_db": 0.1}'   # a branch from OUT/freeze.pt
    CKPT=precompact.pt python refine_ab.py OUT DATASET NAME '{}'  # a branch from before compaction
    RESEED=7 python refine_ab.py OUT DATASET NAME '{}'            # the same, another view order
    SNAPS=1 python refine_ab.py OUT DATASET freeze          # stage 1, also OUT/snap-SSSS.pt after each
                                                            #   evaluation while the count grows
    CKPT=snap-0141.pt FREEZE_UNTIL=270 python refine_ab.py OUT DATASET NAME '{}'   # freeze that snapshot
                                                            #   now (compaction as the rule does) and refine
                                                            #   to 270 s of training in all
    python refine_ab.py OUT --summary                       # OUT/refine-ab.json from the finished branches

Options the checkpoint already fixed are set again where a branch names them: `refine_frac` (the window's
end). The code under test is whatever `worker` imports (ROOT, default: this checkout). Run one at a time,
with nothing else on the machine: budgets are wall seconds. Meshes are not exported (export_mesh false)."""

from __future__ import annotations

import json
import os
import random
import shutil
import sys
from pathlib import Path

ROOT = Path(os.environ.get("ROOT", Path(__file__).resolve().parents[4]))
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _stage1(T, out: Path, precompact: bool) -> None:
    """Patches the trainer to copy its checkpoint where refinement starts (and the state before compaction)."""
    import torch

    compact, start_refine = T.Trainer.compact, T.Trainer._start_refine

    def compact_keeping_state(self, scale=1.0):
        st = self.state()
        o = st["opt"]  # the optimiser's moment dicts are replaced row-wise by compaction: keep the old ones
        st["opt"] = {**o, "m": dict(o["m"]), "v": dict(o["v"]), "lrs": dict(o["lrs"])}
        self._before_compaction = (st, self.n)
        compact(self, scale)

    def start_refine_keeping_checkpoint(self, f, t):
        start_refine(self, f, t)
        self.checkpoint()
        shutil.copy(self.out_dir / "model" / T.CKPT, out / "freeze.pt")
        if precompact and getattr(self, "_before_compaction", None):
            st, n = self._before_compaction
            st.update(refine=self.refine, growth={**self.growth, "n": n}, budget=n,
                      compaction={"from": n, "to": n, "kept": 1.0, "cost_db": 0.0, "bar_db": 0.0})
            torch.save(st, out / "precompact.pt")
        print(f"froze at {t:.1f} s with {self.n} gaussians", flush=True)

    T.Trainer.compact = compact_keeping_state
    T.Trainer._start_refine = start_refine_keeping_checkpoint
    if os.environ.get("SNAPS"):  # the state after every held-out evaluation while the count grows
        eval_subset = T.Trainer.eval_subset

        def eval_subset_keeping_state(self):
            r = eval_subset(self)
            if not self.growth["stopped"] and self.step > 0:
                torch.save(self.state(), out / f"snap-{round(self.elapsed):04d}.pt")
            return r

        T.Trainer.eval_subset = eval_subset_keeping_state


def _branch(T, opts: dict) -> None:
    load = T.Trainer.load

    def load_for_branch(self, st):
        load(self, st)
        if "refine_frac" in opts:  # the window was set at the freeze
            t0, f0, _ = self.refine
            self.refine = (t0, f0, min(self.cfg.max_seconds, t0 * (1 + float(opts["refine_frac"]))))
        if os.environ.get("RESEED"):  # another view order from here on: the trajectory's own noise
            self.pyrng, self.perm = random.Random(int(os.environ["RESEED"])), []

    T.Trainer.load = load_for_branch
    if os.environ.get("FREEZE_UNTIL"):  # a snapshot from growth: freeze it now, as the rule would, and refine
        until = float(os.environ["FREEZE_UNTIL"])  # to this many seconds of training in all
        train_step = T.Trainer.train_step

        def train_step_freezing_first(self, f):
            if not self.growth["stopped"]:
                cur = self.curve[-1]
                self.budget = self.n
                self.growth.update(stopped="psnr", n=self.n, t=cur["t"], forced=True)
                self.compact(cur.get("judge_scale", 1.0))
                self.refine = (self.elapsed, f, until)
                self.growth["refine_until"] = until
                f = self.frac()
            train_step(self, f)

        T.Trainer.train_step = train_step_freezing_first


def summary_rows(out: Path, extra) -> list[dict]:
    """A row per finished branch under out: the figures every A/B reports, then extra(metrics)'s."""
    rows = []
    for m in sorted(out.glob("*/eval/metrics.json")):
        x = json.loads(m.read_text())
        rows.append({"branch": m.parent.parent.name, "psnr": round(x["psnr"], 4), "ssim": round(x["ssim"], 4),
                     "train_seconds": x["train_seconds"], "steps": x["steps"], "n_gaussians": x["n_gaussians"],
                     "model_bytes": x["model_bytes"], "sh_degree": x["sh_degree"], "sh_pruning": x["sh_pruning"],
                     **extra(x), "resumed_from_step": x.get("resumed_from_step")})
    return rows


def write_summary(path: Path, rows: list[dict]) -> None:
    from worker.bench.common import machine_info

    path.write_text(json.dumps({"machine": machine_info(), "rows": rows}, indent=1))


def reconstruct_run(out: Path, ds: str, preset: str, run: Path, opts: dict) -> dict:
    """Trains one branch in run (resuming the checkpoint copied there, if any); returns its metrics."""
    import torch

    from worker.context import StageContext, free_cores
    from worker.datasets import datasets_dir
    from worker.pipeline import ReconstructRequest, reconstruct

    threads = free_cores()
    torch.set_num_threads(threads)
    split = "test" if "lego" in ds else "every-8th"
    ctx = StageContext(out_dir=run, threads=threads, seed=0, resume=True, scene_cache=out / "sfm-cache")
    reconstruct(ReconstructRequest(datasets_dir() / ds, run, "gaussians", preset, opts, split,
                                   sfm_cache=out / "sfm-cache"), ctx)
    return json.loads((run / "eval" / "metrics.json").read_text())


def summary(out: Path) -> None:
    rows = summary_rows(out, lambda x: {"froze_at": x["growth"].get("t"),
                                        "refine_until": x["growth"].get("refine_until"),
                                        "compaction": x["compaction"]})
    write_summary(out / "refine-ab.json", rows)
    for r in rows:
        print(f'{r["branch"]:>20} {r["psnr"]:.3f} dB {r["train_seconds"]:.0f} s {r["model_bytes"] / 1e6:.1f} MB '
              f'SH {r["sh_degree"]}')


def main() -> None:
    out = Path(sys.argv[1])
    if sys.argv[2] == "--summary":
        return summary(out)
    ds, name = sys.argv[2], sys.argv[3]
    opts = json.loads(sys.argv[4]) if len(sys.argv) > 4 and not sys.argv[4].startswith("--") else {}
    opts.setdefault("export_mesh", False)
    from worker.gaussians import trainer as T

    run = out / name
    ckpt = out / os.environ.get("CKPT", "freeze.pt")
    if name != "freeze" and not ckpt.exists():
        sys.exit(f"{ckpt} is missing: run stage 1 first (a run whose growth never froze has no refinement to "
                 "branch from)")
    if run.exists():
        shutil.rmtree(run)
    if name == "freeze":
        (out / "freeze.pt").unlink(missing_ok=True)
        _stage1(T, out, "--precompact" in sys.argv)
    else:
        _branch(T, opts)
        (run / "model").mkdir(parents=True)
        shutil.copy(ckpt, run / "model" / T.CKPT)
    x = reconstruct_run(out, ds, "auto", run, opts)
    print(name, f'{x["psnr"]:.3f} dB', x["train_seconds"], "s", x["model_bytes"], "B", "SH", x["sh_degree"], flush=True)
    if name == "freeze" and not (out / "freeze.pt").exists():
        print(f'growth never froze (stopped: {x["growth"].get("stopped")}): no refinement to branch from', flush=True)


if __name__ == "__main__":
    main()
