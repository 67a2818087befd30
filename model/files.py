"""Writing cache files safely when several processes build the same cache at once."""

from __future__ import annotations

import uuid
from pathlib import Path


def writer_tmp(path: Path) -> Path:
    """A temporary name beside ``path``, unique to this writer (process or thread), keeping its suffix.

    Each writer fills its own file and renames it onto ``path``: two runs that build the same cache
    concurrently (an eval beside a training run) both succeed, and readers only ever see whole files.
    The suffix is kept because ``np.savez`` appends ``.npz`` to names without it.
    """
    return path.with_name(f"{path.stem}.{uuid.uuid4().hex}.tmp{path.suffix}")
