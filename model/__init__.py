"""CCTNet place recognition: the science (no HTTP, no storage)."""

from pathlib import Path

# The shipped model, found from the package wherever the program runs (package data, pyproject.toml).
PACKAGED_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "cctnet.pt"
