"""PNG figures of experiments (matplotlib, headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from control.trajectories import Trajectory
from webapp.experiments.lockstep import Log


def plot_tracking(trajectory: Trajectory, log: Log, path: Path, locked: bool = False) -> None:
    """Reference vs actual tip in 3D and over time, plus the error (like the paper's figure)."""
    ref = np.array(log.reference_m) * 100
    tip = np.array(log.tip_m) * 100
    t = np.array(log.t_s)
    err = np.linalg.norm(tip - ref, axis=1)
    fig = plt.figure(figsize=(12, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot(*ref.T, "k--", lw=1.2, label="reference")
    ax.plot(*tip.T, "C0", lw=1.0, label="tip")
    ax.set_xlabel("x [cm]")
    ax.set_ylabel("y [cm]")
    ax.set_zlabel("z [cm]")
    ax.legend(loc="upper left")
    mode = "prismatic joint locked" if locked else "with prismatic joint"
    ax.set_title(f"{trajectory.name} ({mode}) — simulation")
    for i, axis in enumerate("xyz"):
        a = fig.add_subplot(4, 2, 2 * i + 2)
        a.plot(t, ref[:, i], "k--", lw=1.0)
        a.plot(t, tip[:, i], "C0", lw=0.9)
        a.set_ylabel(f"{axis} [cm]")
        a.tick_params(labelbottom=False)
    a = fig.add_subplot(4, 2, 8)
    a.plot(t, err, "C3", lw=0.9)
    a.set_ylabel("error [cm]")
    a.set_xlabel("t [s]")
    a.set_title(f"mean {err.mean():.2f} cm, max {err.max():.2f} cm", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
