"""The figure every run directory holds: its learning and calibration curves."""

from __future__ import annotations

import math
import os
from typing import Any

__all__ = ["plot_metrics"]


def plot_metrics(rows: list[dict[str, Any]], path: str | os.PathLike, title: str = "") -> None:
    """2×2 panel of test log-likelihood, accuracy, ECE and Brier vs number of labels (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    fig, axes = plt.subplots(2, 2, figsize=(9, 6), sharex=True)
    for ax, (key, label) in zip(axes.ravel(), [("test_loglik", "test log-likelihood"), ("test_acc", "test accuracy"),
                                               ("ece", "ECE (10 bins)"), ("brier", "Brier score")]):
        ax.plot(steps, [r[key] for r in rows], marker=".", lw=1.2)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if key == "test_loglik":
            ax.axhline(math.log(0.5), color="grey", ls=":", lw=1, label="chance (−0.693)")
            ax.legend(loc="lower right", fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("labels queried after warm-up")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)
