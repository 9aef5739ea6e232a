"""PNG plots of a lockstep flight, after thesis Figures 16-27 (estimation) and 32-49 (tracking)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from estimator import quaternion as quat
from offboard import Trajectory


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: the vehicle and CI have no display
    import matplotlib.pyplot as plt

    return plt


def _stacked(plt, tau: np.ndarray, ylabels: tuple[str, ...], curves: list[tuple[np.ndarray, str, str]]):
    """One row per label; each (N, 3) curve contributes its column i to row i (i < 3)."""
    fig, axes = plt.subplots(len(ylabels), 1, figsize=(9, 2.7 * len(ylabels)), sharex=True)
    for i, label in enumerate(ylabels):
        if i < 3:
            for data, style, name in curves:
                axes[i].plot(tau, data[:, i], style, lw=1, label=name)
        axes[i].set_ylabel(label)
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("trajectory time (s)")
    return fig, axes


def write_plots(log, trajectory: Trajectory, out_dir: Path, estimation: bool = True, tracking: bool = True) -> list[Path]:
    """Write the figures for ``log`` (a ``companion.lockstep.FlightLog``) into ``out_dir``."""
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    inside = (log.tau >= 0.0) & (log.tau <= trajectory.duration + 1e-9)
    tau = log.tau[inside]
    ref = trajectory.sample(tau)
    truth_p, truth_q = log.p[inside], log.q[inside]
    truth_e = np.degrees(quat.to_euler(truth_q))
    written: list[Path] = []

    def save(fig, name):
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*ref.p.T, "r-", lw=1, label="reference")
    ax.plot(*truth_p.T, "k-", lw=0.8, label="truth")
    if log.est_p is not None:
        ax.plot(*log.est_p[inside].T, "b--", lw=0.8, label="estimate")
    ax.set_xlabel("x east (m)"), ax.set_ylabel("y north (m)"), ax.set_zlabel("z up (m)")
    ax.legend()
    save(fig, "trajectory_3d.png")

    gnss = log.measurements.get("gnss", []) if log.measurements else []
    if estimation and log.est_p is not None:
        est_p, est_q = log.est_p[inside], log.est_q[inside]
        fig, axes = _stacked(plt, tau, ("x (m)", "y (m)", "z (m)"), [(truth_p, "k-", "truth"), (est_p, "b--", "estimate")])
        if gnss:
            tg = np.array([m.t for m in gnss]) - (log.t[0] - log.tau[0])
            pg = np.array([m.position for m in gnss])
            keep = (tg >= 0) & (tg <= trajectory.duration)
            for i in range(3):
                axes[i].plot(tg[keep], pg[keep, i], "g.", ms=3, label="GNSS")
            axes[0].legend(loc="upper right")
        save(fig, "estimation_position.png")

        err = est_p - truth_p
        q_err = quat.multiply(est_q, quat.conjugate(truth_q))
        err_e = np.degrees(quat.to_euler(q_err))
        fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        axes[0].plot(tau, err * 100.0)
        axes[0].set_ylabel("position error (cm)")
        axes[0].legend(["x", "y", "z"], loc="upper right")
        axes[1].plot(tau, err_e)
        axes[1].set_ylabel("attitude error (°)")
        axes[1].legend(["roll", "pitch", "yaw"], loc="upper right")
        axes[1].set_xlabel("trajectory time (s)")
        save(fig, "estimation_error.png")

        curves = [(truth_e, "k-", "truth"), (np.degrees(quat.to_euler(est_q)), "b--", "estimate")]
        save(_stacked(plt, tau, ("roll (°)", "pitch (°)", "yaw (°)"), curves)[0], "estimation_attitude.png")

    if tracking:
        fig, axes = _stacked(plt, tau, ("x (m)", "y (m)", "z (m)", "tracking error (cm)"),
                             [(ref.p, "r-", "reference"), (truth_p, "k--", "vehicle")])
        axes[3].plot(tau, np.linalg.norm(truth_p - ref.p, axis=1) * 100.0, "b-", lw=1)
        save(fig, "tracking_position.png")

        curves = [(np.degrees(quat.to_euler(ref.q)), "r-", "reference"), (truth_e, "k--", "vehicle")]
        save(_stacked(plt, tau, ("roll (°)", "pitch (°)", "yaw (°)"), curves)[0], "tracking_attitude.png")
    return written
