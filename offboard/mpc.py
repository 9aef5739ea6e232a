"""Model-predictive trajectory tracking over the body-rate + collective-thrust model.

Model (states x = [p (3) world ENU, v (3) world ENU, q (4) body -> world], inputs
u = [c mass-normalised collective thrust (m/s², body +z), ω (3) body FLU rad/s], parameter
d = [a_ext (3) world m/s², k thrust scale]):

    ṗ = v,   v̇ = k c R(q) e_z − g e_z − R diag(drag) Rᵀ v + a_ext,   q̇ = ½ q ⊗ [0, ω]

discretised by one RK4 step per shooting interval. The optimal control problem is a
multiple-shooting least-squares problem: position, velocity and attitude error (vector part
of ``q_ref* ⊗ q``, body frame of the reference) at every node, thrust and rate deviation from
the flatness feed-forward on every interval, input bounds from the vehicle with a planning
margin on thrust, the measured state as the fixed first node.

Solver: sequential quadratic programming with the Gauss-Newton Hessian JᵀJ of the residuals
(always positive semi-definite, so the QPs are convex without any regularisation), each QP
solved by HPIPM, which exploits the stage structure of the variables ordered
``x0, u0, x1, u1, ..., xN``. It is built once and warm-started from the previous plan shifted
by the elapsed time. A few full SQP iterations (not one, as in real-time iteration) keep the
solution converged when the vehicle is at its thrust limit with a model error, where a single
iteration has been seen to diverge; the thrust margin and the online disturbance / thrust
scale estimate (``offboard.disturbance``) remove that model error in the first place. A
merit line search damps the steps a noisy estimate far from the plan would otherwise
overshoot with. IPOPT on the same problem is kept as the measured baseline (``mpc_benchmark``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from estimator import NavState
from estimator import quaternion as quat

from .control import RateCommand
from .disturbance import DisturbanceConfig, DisturbanceEstimator
from .model import VehicleParams
from .sampler import ReferenceSampler
from .trajectory import Reference, Trajectory

NX = 10  # p, v, q
NU = 4  # c, ω
ND = 4  # a_ext, thrust scale
SOLVERS = ("sqp_hpipm", "sqp_qrqp", "sqp_osqp", "ipopt")
NOMINAL_DISTURBANCE = np.array([0.0, 0.0, 0.0, 1.0])


@dataclass(frozen=True)
class MpcConfig:
    """Horizon, weights, bounds and solver of the MPC.

    Weights are on squared errors: position (m), velocity (m/s), attitude as the vector part
    of the error quaternion (≈ half the angle, rad) in the reference body frame (x, y tilt,
    z yaw), thrust (m/s²) and body rates (rad/s).
    """

    horizon: int = field(default=20, metadata={"range": (2, 100)})
    dt: float = field(default=0.05, metadata={"range": (0.005, 0.2), "unit": "s"})
    solver: str = field(default="sqp_hpipm", metadata={"choices": SOLVERS})
    # SQP iterations per control tick (stops earlier once converged). One (RTI) diverged to
    # metres of error at the thrust limit with a 10 % mass error (tests/test_mpc.py); two
    # hold it; a third changed race-lap tracking by < 0.1 mm for +0.5 ms.
    max_iter: int = field(default=2, metadata={"range": (1, 100)})
    # Backtracking steps of the merit line search per SQP iteration (0: full Gauss-Newton
    # steps). Inactive on a nominal lap (every full step is accepted, tracking unchanged,
    # +0.13 ms per solve for the merit evaluation); on a noisy estimate at the thrust limit
    # full steps overshoot, the dynamics gap passes max_gap and the plan is rejected tick
    # after tick: race 3 at the thesis' scenario-1 noise, seeds 0-3, 0.26 / 0.13 / 0.22 m /
    # crash without, 0.14 / 0.13 / 0.15 / 0.15 m with it.
    max_iter_ls: int = field(default=3, metadata={"range": (0, 20)})
    tol: float = field(default=1e-4, metadata={"range": (1e-12, 1.0)})
    w_position: tuple[float, float, float] = field(default=(200.0, 200.0, 500.0), metadata={"range": (0.0, 1e6)})
    w_velocity: tuple[float, float, float] = field(default=(10.0, 10.0, 10.0), metadata={"range": (0.0, 1e6)})
    w_attitude: tuple[float, float, float] = field(default=(50.0, 50.0, 50.0), metadata={"range": (0.0, 1e6)})
    # Input weights: on race mode 3 (own model) 0.5 / 1.0 left 2.5 cm RMSE, 0.05 / 0.1 1.4 cm,
    # 0.02 / 0.03 1.2 cm; lower ones make the loop more aggressive on a noisy estimate.
    w_thrust: float = field(default=0.05, metadata={"range": (1e-6, 1e6)})
    w_rates: tuple[float, float, float] = field(default=(0.1, 0.1, 0.1), metadata={"range": (1e-6, 1e6)})
    # Terminal node weight relative to a stage: stands in for the cost beyond the horizon.
    terminal_scale: float = field(default=2.0, metadata={"range": (0.0, 1e3)})
    # Share of the collective thrust range kept out of the plan at both ends, so that the
    # feedback on the next tick still has authority when the plan rides a limit.
    thrust_margin: float = field(default=0.05, metadata={"range": (0.0, 0.5)})
    # Dynamics gaps (m, m/s, quaternion units) beyond this are not the linearisation error a
    # solution stopped after max_iter may carry (up to ~0.3 recovering from 1.4 m and 50°
    # off) but a broken solve: the plan is rejected.
    max_gap: float = field(default=1.0, metadata={"range": (1e-9, 10.0)})
    # Attitude gain of the fallback command used when no usable plan exists.
    fallback_attitude_gain: float = field(default=8.0, metadata={"range": (0.0, 100.0), "unit": "1/s"})
    # Per-update figures kept (``solve_ms``, ``cpu_ms``, ``iterations``): the newest this many
    # at least, twice as many at most. A service runs for hours at 100 Hz: one entry per tick
    # forever grew each float list by 11.5 MB an hour. 10000 = the last 100 s at 100 Hz.
    timing_window: int = field(default=10000, metadata={"range": (10, 10_000_000)})
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)


def _qmul(p: ca.SX, q: ca.SX) -> ca.SX:
    """Symbolic Hamilton product of (4, 1) quaternions (the numeric one is estimator.quaternion)."""
    return ca.vertcat(p[0] * q[0] - ca.dot(p[1:], q[1:]), p[0] * q[1:] + q[0] * p[1:] + ca.cross(p[1:], q[1:]))


def _qconj(q: ca.SX) -> ca.SX:
    return ca.vertcat(q[0], -q[1:])


def _body_axes(q: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Body y and z axes in the world frame (columns 2 and 3 of R(q)), (3, 1) each."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    r_y = ca.vertcat(2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x))
    r_z = ca.vertcat(2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    return r_y, r_z


def model_step_function(params: VehicleParams) -> ca.Function:
    """``step(x (10), u (4), d (4), h) -> x⁺ (10)``: one RK4 step of length h (s) of the MPC model."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    d = ca.SX.sym("d", ND)
    h = ca.SX.sym("h")
    dx, dy, dz = params.rotor_drag

    def f(x: ca.SX) -> ca.SX:
        v, q = x[3:6], x[6:10]
        r_y, r_z = _body_axes(q)
        # R diag(d) Rᵀ v = Σ dᵢ rᵢ (rᵢ·v), and Σ rᵢ rᵢᵀ = I removes the body x term: a
        # third of the operations of the matrix form, and with dx = dy the r_y term vanishes.
        drag = dx * v + (dy - dx) * r_y * ca.dot(r_y, v) + (dz - dx) * r_z * ca.dot(r_z, v)
        a = d[3] * u[0] * r_z - ca.vertcat(0, 0, params.gravity) - drag + d[:3]
        return ca.vertcat(v, a, 0.5 * _qmul(q, ca.vertcat(0, u[1:])))

    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return ca.Function("mpc_model_step", [x, u, d, h], [x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)], ["x", "u", "d", "h"], ["x_next"])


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


class MpcController:
    """Implements ``offboard.control.Controller``.

    ``solve_ms``: wall time of every ``update`` (sampling, estimation, solve, fallback) in ms;
    ``cpu_ms``: the CPU time of this thread in it (what the solve costs, without the time
    other processes held the core: on a loaded machine the two differ in the tail);
    ``iterations``: SQP (or IPOPT) iterations per solve — each list the newest
    ``config.timing_window`` entries at least and twice as many at most, oldest first;
    ``failures``: updates that returned the fallback command (``ok=False``).
    """

    name = "mpc"

    def __init__(self, params: VehicleParams = VehicleParams(), config: MpcConfig = MpcConfig()):
        if config.solver not in SOLVERS:
            raise ValueError(f"MpcConfig.solver must be one of {SOLVERS}, got {config.solver!r}")
        self.params = params
        self.config = config
        self.N = config.horizon
        c_lo, c_hi = params.thrust_min / params.mass, params.thrust_max / params.mass
        margin = config.thrust_margin * (c_hi - c_lo)
        self.thrust_bounds = (c_lo + margin, c_hi - margin)
        self.rate_bounds = np.asarray(params.body_rate_max, dtype=float)
        self.step = model_step_function(params)
        self._rollout = self.step.mapaccum(self.N)
        self._offsets = np.arange(self.N + 1) * config.dt
        self.disturbance = DisturbanceEstimator(params, config.disturbance)
        self._build_solver()
        self._sampler: ReferenceSampler | None = None
        self.solve_ms: list[float] = []
        self.cpu_ms: list[float] = []
        self.iterations: list[int] = []
        self.failures = 0
        self._forced_failures = 0
        self.reset()

    # ------------------------------------------------------------------ construction
    def _x_index(self, k: int) -> slice:
        return slice(k * (NX + NU), k * (NX + NU) + NX)

    def _u_index(self, k: int) -> slice:
        return slice(k * (NX + NU) + NX, (k + 1) * (NX + NU))

    def _build_solver(self) -> None:
        cfg, N = self.config, self.N
        self._nw = N * (NX + NU) + NX
        w = ca.SX.sym("w", self._nw)
        # Parameters: reference states (N+1, 10), reference inputs (N, 4), disturbance (4).
        p = ca.SX.sym("p", (N + 1) * NX + N * NU + ND)
        x_ref = lambda k: p[k * NX:(k + 1) * NX]  # noqa: E731
        u_ref = lambda k: p[(N + 1) * NX + k * NU:(N + 1) * NX + (k + 1) * NU]  # noqa: E731
        d = p[-ND:]

        sqrt_x = np.sqrt(np.concatenate([cfg.w_position, cfg.w_velocity, cfg.w_attitude]))
        sqrt_u = np.sqrt(np.concatenate([[cfg.w_thrust], cfg.w_rates]))
        residuals, gaps = [], []
        for k in range(N + 1):
            xk, xr = w[self._x_index(k)], x_ref(k)
            e_q = _qmul(_qconj(xr[6:10]), xk[6:10])[1:]
            scale = np.sqrt(cfg.terminal_scale) if k == N else 1.0
            residuals.append(scale * sqrt_x * ca.vertcat(xk[:6] - xr[:6], e_q))
            if k < N:
                uk = w[self._u_index(k)]
                residuals.append(sqrt_u * (uk - u_ref(k)))
                gaps.append(self.step(xk, uk, d, cfg.dt) - w[self._x_index(k + 1)])
        r = ca.vertcat(*residuals)
        g = ca.vertcat(*gaps)
        nlp = {"x": w, "p": p, "f": 0.5 * ca.sumsqr(r), "g": g}

        # Gauss-Newton Hessian: the residuals' curvature and the dynamics' second
        # derivatives are dropped, which keeps every QP convex.
        J = ca.jacobian(r, w)
        sigma = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", g.numel())
        H = ca.mtimes(J.T, J)
        # sqpmethod takes the full symmetric matrix, IPOPT its upper triangle.
        hess = ca.Function(
            "nlp_hess_l", [w, p, sigma, lam_g], [sigma * (ca.triu(H) if cfg.solver == "ipopt" else H)],
            ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"],
        )
        common = {"print_time": False, "error_on_fail": False, "hess_lag": hess, "oracle_options": {"cse": True}}
        if cfg.solver == "ipopt":
            opts = {**common, "ipopt": {"print_level": 0, "sb": "yes", "tol": cfg.tol, "max_iter": 100}}
            self._solver = ca.nlpsol("mpc", "ipopt", nlp, opts)
        else:
            qp = cfg.solver.removeprefix("sqp_")
            qp_opts: dict = {"error_on_fail": False}
            if qp == "hpipm":
                qp_opts.update(N=N, nx=[NX] * (N + 1), nu=[NU] * N + [0], ng=[0] * (N + 1),
                               hpipm={"mode": "speed", "iter_max": 50, "warm_start": 0})
            elif qp == "qrqp":
                qp_opts.update(print_iter=False, print_header=False)
            elif qp == "osqp":
                qp_opts.update(osqp={"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "polish": True})
            opts = {
                **common,
                "qpsol": qp,
                "qpsol_options": qp_opts,
                "max_iter": cfg.max_iter,
                "max_iter_ls": cfg.max_iter_ls,
                "tol_pr": cfg.tol,
                "tol_du": cfg.tol,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
            }
            self._solver = ca.nlpsol("mpc", "sqpmethod", nlp, opts)

        self._u_lo = np.array([self.thrust_bounds[0], *(-self.rate_bounds)])
        self._u_hi = np.array([self.thrust_bounds[1], *self.rate_bounds])
        self._bind_buffers()

    def _bind_buffers(self) -> None:
        """The solver evaluated in place on numpy arrays this object owns (a casadi
        FunctionBuffer): no conversion to and from casadi matrices on every tick, which
        was a sixth of the solve. Inputs are written through the views below."""
        N, solver = self.N, self._solver
        self._args = {name: np.zeros(solver.nnz_in(i)) for i, name in enumerate(solver.name_in())}
        self._res = {name: np.zeros(solver.nnz_out(i)) for i, name in enumerate(solver.name_out())}
        self._buffer, self._evaluate = solver.buffer()
        for i, name in enumerate(solver.name_in()):
            self._buffer.set_arg(i, memoryview(self._args[name]))
        for i, name in enumerate(solver.name_out()):
            self._buffer.set_res(i, memoryview(self._res[name]))
        free = np.full(NX, np.inf)
        # Bounds: the first node is fixed to the measured state (written per solve).
        self._args["lbx"][:] = np.concatenate([np.tile(np.concatenate([-free, self._u_lo]), N), -free])
        self._args["ubx"][:] = np.concatenate([np.tile(np.concatenate([free, self._u_hi]), N), free])
        w0, p = self._args["x0"], self._args["p"]
        self._w0_stages = w0[:-NX].reshape(N, NX + NU)
        self._w0_last = w0[-NX:]
        self._p_x = p[:(N + 1) * NX].reshape(N + 1, NX)
        self._p_u = p[(N + 1) * NX:-ND].reshape(N, NU)
        self._p_d = p[-ND:]
        self._w_stages = self._res["x"][:-NX].reshape(N, NX + NU)

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        """Forget the warm start, the disturbance estimate and the last command."""
        self._plan_t: float | None = None
        self._plan_x: np.ndarray | None = None  # (N+1, 10)
        self._plan_u: np.ndarray | None = None  # (N, 4)
        self._last_thrust: float | None = None
        self.disturbance.reset()

    def fail_next(self, count: int = 1) -> None:
        """Treat the next ``count`` solves as failed (fault injection, ``--fault solver_failure``)."""
        self._forced_failures += int(count)

    @property
    def last_solve_ms(self) -> float:
        return self.solve_ms[-1] if self.solve_ms else float("nan")

    def update(self, t: float, state: NavState, trajectory: Trajectory) -> RateCommand:
        """Command for time ``t``: the first interval's thrust and rates of the plan, the
        reference angular acceleration as feed-forward; the fallback with ``ok=False`` when
        the solver fails."""
        start, cpu_start = time.perf_counter(), time.thread_time()
        if self._sampler is None or self._sampler.trajectory is not trajectory:
            # Half-interval grid: even rows are the nodes, odd rows the interval midpoints.
            self._sampler = ReferenceSampler(trajectory, 2 * self.N, 0.5 * self.config.dt, self.params.rotor_drag)
        ref = self._sampler.window(t)
        finite = bool(np.all(np.isfinite(state.p)) and np.all(np.isfinite(state.v)) and np.all(np.isfinite(state.q)))
        if finite:
            self.disturbance.update(state, self._last_thrust)
        u0 = None
        if finite and self._forced_failures == 0:
            u0 = self._solve(t, state, ref)
        self._forced_failures = max(0, self._forced_failures - 1)
        ok = u0 is not None
        if not ok:
            self.failures += 1
            u0 = self._fallback(t, state if finite else None, ref)
        self._last_thrust = float(u0[0])
        self._keep(self.solve_ms, 1e3 * (time.perf_counter() - start))
        self._keep(self.cpu_ms, 1e3 * (time.thread_time() - cpu_start))
        return RateCommand(t=t, body_rates=u0[1:].copy(), thrust=float(u0[0]), angular_accel=ref.omega_dot[0].copy(), ok=ok)

    # ------------------------------------------------------------------ internals
    def _keep(self, samples: list, value: float) -> None:
        """Append ``value`` to a per-update list, trimmed back to the newest
        ``timing_window`` entries once it holds twice as many (amortised O(1) per append)."""
        samples.append(value)
        window = self.config.timing_window
        if len(samples) > 2 * window:
            del samples[:-window]

    def _x0(self, state: NavState, q_ref0: np.ndarray) -> np.ndarray:
        """Measured state with its quaternion in the reference's hemisphere (same rotation)."""
        q = quat.normalize(state.q)
        q = q if q @ q_ref0 >= 0.0 else -q
        return np.concatenate([state.p, state.v, q])

    def _shifted_plan(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The previous plan evaluated on the new node grid (states linear, inputs held)."""
        if self._plan_t is None:
            return None
        nodes = self._offsets
        s = t - self._plan_t + nodes
        if s[0] < 0.0 or s[0] >= nodes[-1]:
            return None
        i = np.clip(np.searchsorted(nodes, s, side="right") - 1, 0, self.N - 1)
        frac = np.clip((s - nodes[i]) / (nodes[i + 1] - nodes[i]), 0.0, 1.0)[:, None]
        x = (1.0 - frac) * self._plan_x[i] + frac * self._plan_x[i + 1]
        return x, self._plan_u[i[:-1]]

    def _solve(self, t: float, state: NavState, ref: Reference) -> np.ndarray | None:
        N = self.N
        x0 = self._x0(state, ref.q[0])
        # Parameters, written into the solver's input buffer: the reference at the nodes
        # (even rows of the half-interval window) and an interval's input reference at its
        # midpoint (odd rows), the best constant over the interval (to second order); the
        # node value would lag by half an interval.
        x_ref = self._p_x
        x_ref[:, 0:3] = ref.p[::2]
        x_ref[:, 3:6] = ref.v[::2]
        x_ref[:, 6:10] = ref.q[::2]
        d = self._p_d
        d[:] = self.disturbance.parameter
        u_ref = self._p_u
        # Thrust the vehicle needs is the reference's over the estimated thrust scale.
        u_ref[:, 0] = ref.thrust[1::2] / d[3]
        u_ref[:, 1:] = ref.omega[1::2]

        shifted = self._shifted_plan(t)
        if shifted is None:
            # Cold start: the reference inputs rolled out from the state, a guess without
            # dynamics gaps however far the state is from the reference.
            u_guess = np.clip(u_ref, self._u_lo, self._u_hi)
            x_guess = np.vstack([x0, np.asarray(self._rollout(x0, u_guess.T, d, self.config.dt)).T])
        else:
            x_guess, u_guess = shifted
            # The plan and the state may sit in opposite quaternion hemispheres; the model
            # is linear in q, so the negated plan is the same plan.
            if x_guess[0, 6:] @ x0[6:] < 0.0:
                x_guess[:, 6:] *= -1.0
        stages = self._w0_stages
        stages[:, :NX] = x_guess[:N]
        stages[0, :NX] = x0
        np.clip(u_guess, self._u_lo, self._u_hi, out=stages[:, NX:])
        self._w0_last[:] = x_guess[N]
        self._args["lbx"][:NX] = x0
        self._args["ubx"][:NX] = x0

        try:
            self._evaluate()
        except RuntimeError:
            return None
        stats = self._buffer.stats()
        self._keep(self.iterations, int(stats.get("iter_count", -1)))
        w = self._res["x"]
        gap = float(np.max(np.abs(self._res["g"]))) if N else 0.0
        usable = stats.get("success", False) or stats.get("return_status") in ("Maximum_Iterations_Exceeded", "Maximum_Iterations")
        if not (usable and np.all(np.isfinite(w)) and gap <= self.config.max_gap):
            return None
        self._plan_t = t
        self._plan_x = np.vstack([self._w_stages[:, :NX], w[-NX:]])
        self._plan_u = self._w_stages[:, NX:].copy()
        # The plan holds u0 over a whole interval, but it is applied only until the next
        # tick: apply its feedback part on top of the instantaneous feed-forward. On the
        # reference this is the reference input itself, not the interval's best constant,
        # which would leave a steady error (7 mm on a 5 m/s circle).
        u_now = np.concatenate([[ref.thrust[0] / d[3]], ref.omega[0]])
        return np.clip(self._plan_u[0] - u_ref[0] + u_now, self._u_lo, self._u_hi)

    def _fallback(self, t: float, state: NavState | None, ref: Reference) -> np.ndarray:
        """Best safe input (4,) without a fresh solution: the previous plan at this time while
        it lasts, else the reference thrust with rates steering the attitude to the reference."""
        shifted = self._shifted_plan(t)
        if shifted is not None:
            return shifted[1][0].copy()
        rates = ref.omega[0].copy()
        if state is not None:
            # Body-frame rotation from the current to the reference attitude (shortest way).
            q_err = quat.normalize(quat.multiply(quat.conjugate(quat.normalize(state.q)), ref.q[0]))
            rates += self.config.fallback_attitude_gain * 2.0 * q_err[1:]
        return np.clip(np.concatenate([[ref.thrust[0]], rates]), self._u_lo, self._u_hi)


def _model_loop(controller: MpcController, trajectory: Trajectory, seconds: float, period: float) -> np.ndarray:
    """Fly ``controller`` on its own nominal model at ``1 / period`` Hz from a slightly
    perturbed start; returns the position error norm (m) at every tick."""
    ref = trajectory.sample(0.0)
    q0 = quat.multiply(ref.q[0], quat.exp(np.array([0.0, 0.0, np.radians(5.0)])))
    x = np.concatenate([ref.p[0] + [0.10, -0.10, 0.05], ref.v[0] + [0.2, 0.0, 0.0], q0])
    errors = []
    for i in range(int(round(seconds / period))):
        t = i * period
        cmd = controller.update(t, NavState(t=t, p=x[:3], v=x[3:6], q=x[6:]), trajectory)
        u = np.concatenate([[cmd.thrust], cmd.body_rates])
        x = np.asarray(controller.step(x, u, NOMINAL_DISTURBANCE, period)).ravel()
        x[6:] = quat.normalize(x[6:])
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

    Each controller flies ``trajectory`` (``companion bench``: race mode 3) on the MPC's own model for ``seconds`` (default: the whole lap) at the control
    rate, so every solve is warm-started as in flight. Returns ``mpc_solve_ms_{median,p99,
    max}``, ``ipopt_solve_ms_{median,p99,max}`` (whole ``update`` calls, ms, wall), the same
    in CPU time of the solving thread as ``{mpc,ipopt}_cpu_solve_ms_*``, the failure
    counts ``mpc_failures``/``ipopt_failures`` and the model-loop tracking error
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
    return out
