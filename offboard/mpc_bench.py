"""Solve-time benchmark of the MPC against IPOPT on the same problem (``companion bench``)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from estimator import NavState
from estimator import quaternion as quat

from .model import VehicleParams
from .mpc import NOMINAL_DISTURBANCE, NX, MpcConfig, MpcController
from .sampler import ReferenceSampler
from .trajectory import Trajectory


def summarize_ms(samples: list[float] | np.ndarray, prefix: str) -> dict[str, float]:
    """``{prefix}_solve_ms_{median,p99,max}`` of solve times in milliseconds."""
    s = np.asarray(samples, dtype=float)
    if s.size == 0:
        return {f"{prefix}_solve_ms_{k}": float("nan") for k in ("median", "p99", "max")}
    return {
        f"{prefix}_solve_ms_median": float(np.median(s)),
        f"{prefix}_solve_ms_p99": float(np.percentile(s, 99)),
        f"{prefix}_solve_ms_max": float(np.max(s)),
    }


def _model_loop(controller: MpcController, trajectory: Trajectory, seconds: float, period: float) -> np.ndarray:
    """Fly ``controller`` on its own nominal model at ``1 / period`` Hz from a slightly
    perturbed start; returns the position error norm (m) at every tick."""
    sampler = ReferenceSampler(trajectory, *controller.reference_grid, controller.params.rotor_drag)
    ref = trajectory.sample(0.0)
    q0 = quat.multiply(ref.q[0], quat.exp(np.array([0.0, 0.0, np.radians(5.0)])))
    x = np.concatenate([ref.p[0] + [0.10, -0.10, 0.05], ref.v[0] + [0.2, 0.0, 0.0], q0, np.zeros(controller.nx - NX)])
    errors = []
    for i in range(int(round(seconds / period))):
        t = i * period
        omega = x[10:13] if controller.nx > NX else np.zeros(3)
        cmd = controller.command(NavState(t=t, p=x[:3], v=x[3:6], q=x[6:10], omega=omega), sampler.window(t))
        u = np.concatenate([[cmd.thrust], cmd.body_rates])
        x = np.asarray(controller.step(x, u, NOMINAL_DISTURBANCE, period)).ravel()
        x[6:10] = quat.normalize(x[6:10])
        errors.append(np.linalg.norm(x[:3] - trajectory.sample(t + period).p[0]))
    return np.asarray(errors)


def mpc_benchmark(
    trajectory: Trajectory,
    seconds: float | None = None,
    params: VehicleParams = VehicleParams(),
    config: MpcConfig = MpcConfig(),
    period: float = 0.01,
) -> dict[str, float]:
    """Solve-time benchmark of the configured MPC and of IPOPT on the same problem.

    Each controller flies ``trajectory`` (``companion bench``: race mode 3) on the MPC's own
    model for ``seconds`` (default: the whole lap) at the control rate, so every solve is
    warm-started as in flight. Returns ``mpc_solve_ms_{median,p99,max}``,
    ``ipopt_solve_ms_{median,p99,max}`` (whole ``command`` calls, ms, wall), the same in CPU
    time of the solving thread as ``{mpc,ipopt}_cpu_solve_ms_*``, ``ipopt_over_mpc`` (median
    wall ratio), the failure counts ``mpc_failures``/``ipopt_failures``, ``mpc_compiled``
    (1 when the MPC ran compiled C) and the model-loop tracking error
    ``{mpc,ipopt}_model_loop_position3d_rmse_m`` (a sanity check, not the flight result).
    """
    seconds = trajectory.duration if seconds is None else seconds
    out: dict[str, float] = {}
    # Every update of the run in the statistics: the window holds them all.
    window = max(config.timing_window, int(round(seconds / period)))
    for prefix, cfg in (("mpc", config), ("ipopt", replace(config, solver="ipopt"))):
        controller = MpcController(params, replace(cfg, timing_window=window))
        errors = _model_loop(controller, trajectory, seconds, period)
        out.update(summarize_ms(controller.solve_ms, prefix))
        out.update(summarize_ms(controller.cpu_ms, f"{prefix}_cpu"))
        out[f"{prefix}_failures"] = controller.failures
        out[f"{prefix}_model_loop_position3d_rmse_m"] = float(np.sqrt(np.mean(errors**2)))
        out[f"{prefix}_compiled"] = int(controller.compiled is not None)
    out["ipopt_over_mpc"] = out["ipopt_solve_ms_median"] / out["mpc_solve_ms_median"]
    return out
