"""Where the experiments write: under ``runs/experiments/`` (git-ignored) unless ``--out``
names another place (``experiments/results/`` to refresh the committed record), and never
over an existing output unless ``--overwrite`` is given."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

RUNS = Path(__file__).resolve().parents[1] / "runs" / "experiments"


def options(ap: argparse.ArgumentParser, default: str) -> None:
    """Add ``--out`` (default None: the script uses ``RUNS / default``) and ``--overwrite``."""
    ap.add_argument("--out", type=Path, default=None,
                    help=f"output path (default runs/experiments/{default})")
    ap.add_argument("--overwrite", action="store_true", help="replace existing outputs")


def target(path: str | Path, overwrite: bool, *names: str) -> Path:
    """``path``, a file, or with ``names`` the directory of those files; made ready to write
    (its directory created). Exits with a one-line message if an output already exists and
    ``overwrite`` is false."""
    path = Path(path)
    for p in [path / n for n in names] if names else [path]:
        if p.exists() and not overwrite:
            sys.exit(f"{p} exists: pass --overwrite or choose another --out")
    (path if names else path.parent).mkdir(parents=True, exist_ok=True)
    return path
