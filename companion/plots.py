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


def write_plots(log, trajectory: Trajectory, out_dir: Path, estimation: bool = True, tracking: bool = True) -> list[Path]:
    """Write the figures for ``log`` (a ``sitl.lockstep.FlightLog``) into ``out_dir``."""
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
        fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        for i, name in enumerate("xyz"):
            axes[i].plot(tau, truth_p[:, i], "k-", lw=1, label="truth")
            axes[i].plot(tau, est_p[:, i], "b--", lw=1, label="estimate")
            if gnss:
                tg = np.array([m.t for m in gnss]) - (log.t[0] - log.tau[0])
                pg = np.array([m.position for m in gnss])
                keep = (tg >= 0) & (tg <= trajectory.duration)
                axes[i].plot(tg[keep], pg[keep, i], "g.", ms=3, label="GNSS")
            axes[i].set_ylabel(f"{name} (m)")
        axes[0].legend(loc="upper right")
        axes[-1].set_xlabel("trajectory time (s)")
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

        fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        est_e = np.degrees(quat.to_euler(est_q))
        for i, name in enumerate(("roll", "pitch", "yaw")):
            axes[i].plot(tau, truth_e[:, i], "k-", lw=1, label="truth")
            axes[i].plot(tau, est_e[:, i], "b--", lw=1, label="estimate")
            axes[i].set_ylabel(f"{name} (°)")
        axes[0].legend(loc="upper right")
        axes[-1].set_xlabel("trajectory time (s)")
        save(fig, "estimation_attitude.png")

    if tracking:
        fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
        for i, name in enumerate("xyz"):
            axes[i].plot(tau, ref.p[:, i], "r-", lw=1, label="reference")
            axes[i].plot(tau, truth_p[:, i], "k--", lw=1, label="vehicle")
            axes[i].set_ylabel(f"{name} (m)")
        axes[3].plot(tau, np.linalg.norm(truth_p - ref.p, axis=1) * 100.0, "b-", lw=1)
        axes[3].set_ylabel("tracking error (cm)")
        axes[0].legend(loc="upper right")
        axes[-1].set_xlabel("trajectory time (s)")
        save(fig, "tracking_position.png")

        ref_e = np.degrees(quat.to_euler(ref.q))
        fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        for i, name in enumerate(("roll", "pitch", "yaw")):
            axes[i].plot(tau, ref_e[:, i], "r-", lw=1, label="reference")
            axes[i].plot(tau, truth_e[:, i], "k--", lw=1, label="vehicle")
            axes[i].set_ylabel(f"{name} (°)")
        axes[0].legend(loc="upper right")
        axes[-1].set_xlabel("trajectory time (s)")
        save(fig, "tracking_attitude.png")
    return written
