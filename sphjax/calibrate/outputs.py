"""Output files of a calibration run besides its checkpoint: ``history.csv`` and
``history.png``."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

HISTORY = "history.csv"
PLOT = "history.png"


def write_history(out: Path, history: list, names: Sequence[str]) -> Path:
    """history.csv: iteration, loss, parameters, gradients (d loss / d parameter)."""
    path = out / HISTORY
    cols = ["iteration", "loss", *names, *(f"grad_{n}" for n in names), "wall_s"]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for row in history:
            w.writerow([row.get(c, "") for c in cols])
    return path


def plot_history(out: Path, history: list, names: Sequence[str],
                 truth: dict | None = None) -> Path:
    """history.png: loss (log scale) and each parameter against the iteration."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [r["iteration"] for r in history]
    fig, axes = plt.subplots(1, 1 + len(names), figsize=(4 * (1 + len(names)), 3.2))
    axes[0].semilogy(it, [r["loss"] for r in history], "k.-")
    axes[0].set(xlabel="iteration", ylabel="RMSE of v/v_B", title="loss")
    for ax, n in zip(axes[1:], names, strict=True):
        ax.plot(it, [r[n] for r in history], ".-")
        if truth and n in truth:
            ax.axhline(truth[n], color="r", ls="--", label="truth")
            ax.legend()
        ax.set(xlabel="iteration", title=n)
    fig.tight_layout()
    path = out / PLOT
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
