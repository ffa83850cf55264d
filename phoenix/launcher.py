"""Start Phoenix services as local processes (no container engine needed).

`ServiceProcess` runs `python -m phoenix.cli serve <service> ... --host H --port P` and waits for
its /healthz; `phoenix up` and the tests both use it.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]

DEFAULT_PORTS = {"mpm": 8001, "mcm": 8002, "policy": 8003, "simulator": 8004, "orchestrator": 8000}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServiceProcess:
    """One service subprocess, healthy on return from the constructor."""

    def __init__(self, args: list[str], port: int | None = None, host: str = "127.0.0.1",
                 timeout_s: float = 120.0, log_path: Path | None = None) -> None:
        self.args = args
        self.port = port or free_port()
        self.url = f"http://{host}:{self.port}"
        # Output goes to a file, never to an unread pipe that could fill and block the server.
        if log_path is None:
            fd, name = tempfile.mkstemp(prefix="phoenix-" + "-".join(args[:2]) + "-", suffix=".log")
            os.close(fd)
            log_path = Path(name)
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "w")
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "phoenix.cli", *args, "--host", host, "--port", str(self.port)],
            cwd=ROOT,
            env=env,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self._wait_healthy(timeout_s)

    def _wait_healthy(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        # One client for every poll: each new httpx client loads the CA bundle (about 0.1 s of CPU
        # here), which a poll every 0.2 s would spend while the server itself is starting.
        with httpx.Client(timeout=1.0) as http:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    output = self.log_path.read_text()[-4000:]
                    raise RuntimeError(f"`phoenix {' '.join(self.args)}` exited with {self.proc.returncode}:\n{output}")
                try:
                    if http.get(f"{self.url}/healthz").status_code == 200:
                        return
                except httpx.HTTPError:
                    time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"`phoenix {' '.join(self.args)}` was not healthy after {timeout_s:.0f} s")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
