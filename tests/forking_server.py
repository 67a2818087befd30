"""Start the real service many times quickly, for crash tests: import the heavy modules (torch, faiss, the
app) once, then fork one server process per ``start`` line read on stdin and print its pid.

Each child runs exactly what ``cctnet serve`` runs (``service.server.serve(create_app(settings))``) in a fresh
process, so a SIGKILL of the printed pid kills a real server mid-flight; only the ~3 s of imports are
shared. Nothing but imports runs before a fork (no torch op, no thread), so forking is safe.

Usage: ``python -m tests.forking_server DATA_DIR MODEL_PATH PORT LOG_PATH``.
"""

from __future__ import annotations

import os
import signal
import sys
import traceback
from pathlib import Path

HOST = "127.0.0.1"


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
