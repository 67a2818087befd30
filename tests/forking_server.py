"""Start the real service many times quickly, for crash tests: import the heavy modules (torch, faiss, the
app) once, then fork one server process per ``start`` line read on stdin and print its pid.

Each child runs exactly what ``cctnet serve`` runs (``service.server.serve(create_app(settings))``) in a fresh
process, so a SIGKILL of the printed pid kills a real server mid-flight; only the ~3 s of imports are
shared. Nothing but imports runs before a fork (no torch op, no thread), so forking is safe.

Usage: ``python -m tests.forking_server DATA_DIR MODEL_PATH PORT LOG_PATH``; tests drive it through
``ForkedServer``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path

HOST = "127.0.0.1"
READY_TIMEOUT_S = 60.0
POLL_S = 0.05


class ForkedServer:
    """The test side: one launcher (this module) that has imported torch and the app; ``start`` forks a real
    server and waits until it is ready, ``kill`` SIGKILLs it, ``close`` ends the launcher."""

    def __init__(self, root: Path, name: str, model: Path, env: dict[str, str] | None = None) -> None:
        from service.process import free_port

        self.name = name
        self.port = free_port()
        self.url = f"http://{HOST}:{self.port}"
        self.log = root / f"{name}.log"
        self.data_dir = root / f"data-{name}"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.pid: int | None = None
        repo = Path(__file__).resolve().parent.parent
        self._launcher = subprocess.Popen(
            [sys.executable, "-m", "tests.forking_server", str(self.data_dir), str(model), str(self.port),
             str(self.log)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, cwd=repo, text=True,
            env={**os.environ, **(env or {})})

    def fork(self) -> None:
        self._launcher.stdin.write("start\n")
        self._launcher.stdin.flush()
        self.pid = int(self._launcher.stdout.readline())

    def wait_ready(self) -> dict:
        """The ready answer (``/readyz``) of the forked server."""
        import httpx

        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline:
            if not self.alive():
                raise RuntimeError(f"server {self.name} died at start:\n{self.log.read_text()[-3000:]}")
            try:
                r = httpx.get(f"{self.url}/readyz", timeout=2.0)
                if r.status_code == 200:
                    return r.json()
            except httpx.HTTPError:
                pass
            time.sleep(POLL_S)
        raise RuntimeError(f"server {self.name} not ready:\n{self.log.read_text()[-3000:]}")

    def start(self) -> dict:
        self.fork()
        return self.wait_ready()

    def alive(self) -> bool:
        if self.pid is None:
            return False
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        return True

    def kill(self) -> None:
        os.kill(self.pid, signal.SIGKILL)
        while self.alive():
            time.sleep(POLL_S / 5)

    def close(self) -> None:
        if self.alive():
            self.kill()
        self._launcher.stdin.close()
        self._launcher.wait(timeout=30)


def _serve(data_dir: Path, model: Path, port: int, log_path: Path) -> None:
    from service.app import create_app
    from service.config import Settings
    from service.server import serve

    log = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(log, 1)
    os.dup2(log, 2)
    settings = Settings(host=HOST, port=port, data_dir=data_dir, model_path=model, auth_enabled=False)
    serve(create_app(settings), settings, log_level="warning")


def main(argv: list[str]) -> int:
    data_dir, model_path, port, log_path = Path(argv[0]), Path(argv[1]), int(argv[2]), Path(argv[3])
    import faiss  # noqa: F401 - imported before the forks on purpose
    import torch  # noqa: F401
    import uvicorn  # noqa: F401

    import model.checkpoint  # noqa: F401
    import service.api.keyframes  # noqa: F401
    import service.api.query  # noqa: F401
    import service.app  # noqa: F401
    import service.server  # noqa: F401
    import service.store.sqlite  # noqa: F401

    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the kernel reaps killed servers: no zombies
    for line in sys.stdin:
        if line.strip() != "start":
            break
        pid = os.fork()
        if pid == 0:
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            code = 0
            try:
                _serve(data_dir, model_path, port, log_path)
            except BaseException:  # noqa: BLE001 - a forked child must never return into the loop
                traceback.print_exc()
                code = 1
            finally:
                os._exit(code)
        print(pid, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
