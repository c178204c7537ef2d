"""Start `photofield serve` as a real process tree (for tests and benchmarks) and get a token for it."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from worker.settings import REPO_ROOT


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class LiveServer:
    url: str
    token: str
    data_dir: Path
    proc: subprocess.Popen
    env: dict

    def cli(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "server.cli", *args], env=self.env, capture_output=True,
                              text=True, timeout=120, cwd=REPO_ROOT)

    def new_token(self, owner: str, role: str = "user") -> str:
        out = self.cli("token", "create", owner, "--role", role)
        if out.returncode != 0:
            raise RuntimeError(out.stderr)
        return out.stdout.strip().splitlines()[-1]

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()


def start_server(data_dir: Path, extra_env: dict | None = None, workers: int = 1, port: int | None = None,
                 fast_leases: bool = True) -> LiveServer:
    port = port or free_port()
    env = {**os.environ, "PHOTOFIELD_DATA_DIR": str(data_dir), **(extra_env or {})}
    if fast_leases:  # notice lost workers in seconds rather than the production default
        env = {"PHOTOFIELD_LEASE_SECONDS": "6", "PHOTOFIELD_HEARTBEAT_SECONDS": "1",
               "PHOTOFIELD_REAPER_SECONDS": "1", "PHOTOFIELD_CANCEL_GRACE_SECONDS": "2", **env}
    log = open(data_dir.parent / f"server-{port}.log", "ab")  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--workers",
                             str(workers)], env=env, cwd=REPO_ROOT, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise RuntimeError(f"server exited: {(data_dir.parent / f'server-{port}.log').read_text()[-3000:]}")
        time.sleep(0.3)
    else:
        raise RuntimeError("server did not answer /healthz within 60 s")
    srv = LiveServer(url, "", data_dir, proc, env)
    srv.token = srv.new_token("alice")
    return srv
