"""Run a pycolmap call that takes no cancellation token (global mapping) in a child process, so that a
cancel can stop it: the parent polls the job's cancel flag and terminates the child."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import traceback

# Load the system libz before pycolmap: pycolmap's extension carries its own zlib symbols, and a libz.so.1
# first loaded as *its* dependency binds deflateInit2_ to them, so every later PNG write (cv2, Pillow)
# aborts in deflateEnd ("free(): invalid pointer"). Python's zlib module loads libz.so.1 cleanly first.
import zlib  # noqa: F401  (see above)
from pathlib import Path
from typing import Any

from worker.context import StageContext
from worker.errors import Canceled, PipelineError


def _global_mapping(a: dict[str, Any]) -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 1
    pycolmap.set_random_seed(a["seed"])
    opts = pycolmap.GlobalPipelineOptions()
    opts.num_threads = a["threads"]
    opts.random_seed = a["seed"]
    opts.min_model_size = a["min_model_size"]
    m = opts.mapper
    m.num_threads = a["threads"]
    m.random_seed = a["seed"]
    # the mapper hands random_seed on to these when >= 0; set them too, in case a version does not
    m.rotation_averaging.random_seed = a["seed"]
    m.global_positioning.random_seed = a["seed"]
    m.retriangulation.random_seed = a["seed"]
    m.bundle_adjustment.refine_principal_point = bool(a["refine_pp"])
    m.bundle_adjustment.ceres.use_gpu = False
    opts.mapper = m
    out = Path(a["out"])
    recs = pycolmap.global_mapping(a["db"], a["images"], str(out), options=opts)
    for k, r in recs.items():
        d = out / str(k)
        d.mkdir(parents=True, exist_ok=True)
        r.write_binary(str(d))


_JOBS = {"global": _global_mapping}


def _main(kind: str, args: dict[str, Any]) -> None:
    try:
        _JOBS[kind](args)
    except BaseException:  # noqa: BLE001
        (Path(args["out"]) / "child_error.txt").write_text(traceback.format_exc())
        raise SystemExit(3) from None


def run_in_child(kind: str, args: dict[str, Any], ctx: StageContext) -> None:
    """`python -m worker.sfm.child KIND ARGS.json` (a fresh interpreter: no fork of a threaded parent,
    no re-import of the caller's __main__)."""
    out = Path(args["out"])
    out.mkdir(parents=True, exist_ok=True)
    argf = out / "child_args.json"
    argf.write_text(json.dumps(args))
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    log = open(out / "child.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-m", "worker.sfm.child", kind, str(argf)], stdout=log,
                            stderr=subprocess.STDOUT, env=env, cwd=root, start_new_session=True)
    try:
        while proc.poll() is None:
            try:
                proc.wait(0.25)
            except subprocess.TimeoutExpired:
                pass
            if proc.poll() is None and ctx.canceled():
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                raise Canceled()
    except BaseException:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        raise
    finally:
        log.close()
    proc.exitcode = proc.returncode  # type: ignore[attr-defined]
    if proc.exitcode != 0:
        err = Path(args["out"]) / "child_error.txt"
        logf = out / "child.log"
        msg = err.read_text()[-2000:] if err.exists() else (
            logf.read_text(errors="replace")[-2000:] if logf.exists() else "") or f"exit code {proc.exitcode}"
        if proc.exitcode in (-9, 137):
            raise PipelineError("OUT_OF_MEMORY", f"{kind} mapping was killed (out of memory?)",
                                details={"exitcode": proc.exitcode})
        raise PipelineError("SFM_NO_RECONSTRUCTION", f"{kind} mapping failed: {msg.strip().splitlines()[-1]}",
                            details={"log": msg, "exitcode": proc.exitcode})


if __name__ == "__main__":
    _main(sys.argv[1], json.loads(Path(sys.argv[2]).read_text()))
