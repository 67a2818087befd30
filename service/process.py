"""Run the service as a real uvicorn process on a free loopback port (the demo and the end-to-end tests)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

READY_TIMEOUT_S = 120.0
POLL_S = 0.2
STOP_TIMEOUT_S = 15.0
LOOPBACK = "127.0.0.1"
THIS_TREE = Path(__file__).resolve().parent.parent  # the checkout this module belongs to
# The glibc heap settings the Docker image and docker-compose.yml run the service with (docs/reliability.md,
# "Figures: memory under load"); tests/test_service_docker.py holds the three places to the same values.
DEPLOYMENT_MALLOC_ENV: dict[str, str] = {"MALLOC_ARENA_MAX": "2", "MALLOC_MMAP_THRESHOLD_": "131072"}


class ServiceStartError(RuntimeError):
    """The service process exited or did not become ready; the message holds its log tail."""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


class ServiceProcess:
    """``with ServiceProcess(data_dir, model_path) as svc: Client(svc.url)``; ``restart()`` keeps the port.

    Auth is off (allowed on loopback only); pass ``auth=True`` to require keys. ``source_root`` runs the
    ``service`` package of another checkout of the repository (its working directory and ``PYTHONPATH``;
    the benches compare two commits this way); default: this one.
    """

    def __init__(self, data_dir: Path | str, model_path: Path | str, auth: bool = False,
                 extra_env: dict[str, str] | None = None, log_path: Path | str | None = None,
                 source_root: Path | str | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.model_path = Path(model_path)
        self.auth = auth
        self.port = free_port()
        self.url = f"http://{LOOPBACK}:{self.port}"
        self.extra_env = extra_env or {}
        self.log_path = Path(log_path) if log_path else self.data_dir / "service.log"
        self.source_root = Path(source_root).resolve() if source_root else THIS_TREE
        self._proc: subprocess.Popen[bytes] | None = None

    def start(self) -> ServiceProcess:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, **self.extra_env}
        if self.source_root != THIS_TREE:
            env["PYTHONPATH"] = str(self.source_root)
        cmd = [sys.executable, "-m", "service.cli", "serve", "--host", LOOPBACK, "--port", str(self.port),
               "--data-dir", str(self.data_dir), "--model", str(self.model_path)]
        if not self.auth:
            cmd.append("--no-auth")
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        self._proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                      cwd=self.source_root)
        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise ServiceStartError(f"service exited with {self._proc.returncode}:\n{self.log_tail()}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(POLL_S)
        self.stop()
        raise ServiceStartError(f"service not ready after {READY_TIMEOUT_S:.0f} s:\n{self.log_tail()}")

    def stop(self) -> None:
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._proc = None
            self._log.close()

    @property
    def pid(self) -> int | None:
        """The server process's id while it runs (uvicorn serves in this process: its RSS is the server's)."""
        return self._proc.pid if self._proc is not None else None

    def kill(self) -> None:
        """SIGKILL, no graceful shutdown (crash tests)."""
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait()
            self._proc = None
            self._log.close()

    def restart(self) -> None:
        self.stop()
        self.start()

    def log_tail(self, chars: int = 4000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def __enter__(self) -> ServiceProcess:
        return self.start()

    def __exit__(self, *_: object) -> None:
        self.stop()
