"""Plots of an estimated trajectory against its ground truth (matplotlib, no display needed)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .trajectory_metrics import Associated, ate_errors  # noqa: E402


def plot_trajectories(assoc: Associated, path: str | Path, title: str = "") -> Path:
    """PNG: top view (the two axes of largest ground-truth extent) and the ATE over time."""
    gt, est = assoc.gt.positions_xyz, assoc.est.positions_xyz
    a, b = np.argsort(np.ptp(gt, axis=0))[::-1][:2]
    names = "xyz"
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 5.5), gridspec_kw={"width_ratios": [1.3, 1]})
    ax0.plot(gt[:, a], gt[:, b], "k-", lw=1.5, label="ground truth")
    ax0.plot(est[:, a], est[:, b], "-", color="tab:orange", lw=1.2, label=f"estimate ({assoc.alignment} aligned)")
    ax0.plot(gt[0, a], gt[0, b], "go", label="start")
    ax0.set_xlabel(f"{names[a]} [m]")
    ax0.set_ylabel(f"{names[b]} [m]")
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.grid(alpha=0.3)
    ax0.legend(loc="best", fontsize=8)
    t = (assoc.stamps_ns - assoc.stamps_ns[0]) / 1e9
    ax1.plot(t, ate_errors(assoc), color="tab:red", lw=1.0)
    ax1.set_xlabel("time [s]")
    ax1.set_ylabel("position error [m]")
    ax1.grid(alpha=0.3)
    fig.suptitle(title or "trajectory")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
