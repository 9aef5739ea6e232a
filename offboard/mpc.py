"""Model-predictive trajectory tracking over the body-rate + collective-thrust model.

Model (states x = [p (3) world ENU, v (3) world ENU, q (4) body -> world] and, with a rate
model, ω (3) the body rate the FC flies; inputs u = [c mass-normalised collective thrust
(m/s², body +z), ω_cmd (3) commanded body FLU rad/s]; parameter d = [a_ext (3) world m/s²,
k thrust scale]):

    ṗ = v,   v̇ = k c R(q) e_z − g e_z − R diag(drag) Rᵀ v + a_ext,   q̇ = ½ q ⊗ [0, ω]

with ω = ω_cmd (the FC flies the commanded rate at once, ``rate_time_constant`` zero) or
ω̇ = (ω_cmd − ω) / τ per axis (a rate loop that lags, as PX4's does: see
``offboard.rate_model``); the measured body rate is then the first node's ω. Discretised by
RK4 per shooting interval. The optimal control problem is a multiple-shooting
least-squares problem: position, velocity and attitude error (vector part of
``q_ref* ⊗ q``, body frame of the reference) and the rate state's error at every node,
thrust and commanded-rate deviation from the flatness feed-forward on every interval (for a
lagging FC the feed-forward command is ``ω_ref + τ ω̇_ref``), input bounds from the vehicle
with a planning margin on thrust, the measured state as the fixed first node. Weights are
parameters of the problem, not constants in it, so one compiled problem serves every tuning.

Interface (agilicious' ``getCommand(state, setpoints)``): ``command(state, reference,
disturbance)`` takes the reference window on the ``reference_grid`` (the Pilot owns the
sampler, the disturbance observer and the fallback); ``update(t, state, trajectory)`` is the
stand-alone form for use without a Pilot (own sampler, nominal model).

Solver: sequential quadratic programming with the Gauss-Newton Hessian JᵀJ of the residuals
(always positive semi-definite, so the QPs are convex without any regularisation), each QP
solved by HPIPM, which exploits the stage structure of the variables ordered
``x0, u0, x1, u1, ..., xN``. It is built once and warm-started from the previous plan shifted
by the elapsed time. A few full SQP iterations (not one, as in real-time iteration) keep the
solution converged when the vehicle is at its thrust limit with a model error, where a single
iteration has been seen to diverge; the thrust margin and the online disturbance / thrust
scale estimate (``offboard.disturbance``) remove that model error in the first place. A
merit line search damps the steps a noisy estimate far from the plan would otherwise
overshoot with. The problem's functions are compiled to C and cached (``offboard.codegen``)
when a C compiler is present. IPOPT on the same problem is kept as the measured baseline
(``offboard.mpc_bench``).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from estimator import NavState
from estimator import quaternion as quat

from .codegen import compiled_library
from .control import RateCommand
from .disturbance import DisturbanceConfig
from .model import VehicleParams
from .sampler import ReferenceSampler
from .trajectory import Reference, Trajectory

log = logging.getLogger(__name__)

NX = 10  # p, v, q (13 with the rate state ω)
NU = 4  # c, ω_cmd
ND = 4  # a_ext, thrust scale
SOLVERS = ("sqp_hpipm", "sqp_qrqp", "sqp_osqp", "ipopt")
NOMINAL_DISTURBANCE = np.array([0.0, 0.0, 0.0, 1.0])
COMPILE = ("auto", "off")


@dataclass(frozen=True)
class MpcConfig:
    """Horizon, weights, bounds, FC rate model and solver of the MPC.

    Weights are on squared errors: position (m), velocity (m/s), attitude as the vector part
    of the error quaternion (≈ half the angle, rad) in the reference body frame (x, y tilt,
    z yaw), thrust (m/s²) and body rates (rad/s; commanded, and with a rate model also the
    flown rate's deviation from the reference).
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
    # The FC's body-rate response: first-order time constant per axis (roll, pitch, yaw),
    # ``companion identify-rates`` fits it. All zero: the commanded rate is flown at once
    # (this project's simulated FC); config/fc_px4.toml has PX4 SITL + SIH's.
    rate_time_constant: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata={"range": (0.0, 2.0), "unit": "s"})
    # "auto": compile the problem's functions to C when a C compiler is present (cached in
    # the user cache directory, see offboard.codegen); "off": always interpreted.
    compile: str = field(default="auto", metadata={"choices": COMPILE})
    # Per-update figures kept (``solve_ms``, ``cpu_ms``, ``iterations``): the newest this many
    # at least, twice as many at most. A service runs for hours at 100 Hz: one entry per tick
    # forever grew each float list by 11.5 MB an hour. 10000 = the last 100 s at 100 Hz.
    timing_window: int = field(default=10000, metadata={"range": (10, 10_000_000)})
    # The disturbance / thrust-scale observer the Pilot runs for this controller.
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)

    @property
    def rate_model(self) -> bool:
        """True when the model carries the FC's rate response (all time constants > 0)."""
        return any(tau > 0.0 for tau in self.rate_time_constant)

    def __post_init__(self) -> None:
        if self.rate_model and min(self.rate_time_constant) < 0.005:
            raise ValueError(f"rate_time_constant must be all 0 (no rate model) or all >= 0.005 s, "
                             f"got {list(self.rate_time_constant)}")


@dataclass(frozen=True, slots=True)
class Prediction:
    """The plan of the last successful solve: node times ``t`` (N+1,) on the trajectory's
    clock, states (N+1, nx) ``[p, v, q(, ω)]`` and inputs (N, 4) ``[c, ω_cmd]``."""

    t: np.ndarray
    states: np.ndarray
    inputs: np.ndarray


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


def model_step_function(params: VehicleParams, rate_time_constant: tuple[float, float, float] = (0.0, 0.0, 0.0),
                        substeps: int = 1) -> ca.Function:
    """``step(x (nx), u (4), d (4), h) -> x⁺ (nx)``: ``substeps`` RK4 steps over a length h (s)
    of the MPC model; nx = 10, or 13 with the rate state when ``rate_time_constant`` is
    positive. RK4 over a step much longer than a rate time constant is neither accurate nor
    stable: see ``substeps_for``."""
    tau = np.asarray(rate_time_constant, dtype=float)
    lag = bool(np.any(tau > 0.0))
    nx = NX + 3 if lag else NX
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", NU)
    d = ca.SX.sym("d", ND)
    h = ca.SX.sym("h")
    dx, dy, dz = params.rotor_drag

    def f(x: ca.SX) -> ca.SX:
        v, q = x[3:6], x[6:10]
        omega = x[10:13] if lag else u[1:]
        r_y, r_z = _body_axes(q)
        # R diag(d) Rᵀ v = Σ dᵢ rᵢ (rᵢ·v), and Σ rᵢ rᵢᵀ = I removes the body x term: a
        # third of the operations of the matrix form, and with dx = dy the r_y term vanishes.
        drag = dx * v + (dy - dx) * r_y * ca.dot(r_y, v) + (dz - dx) * r_z * ca.dot(r_z, v)
        a = d[3] * u[0] * r_z - ca.vertcat(0, 0, params.gravity) - drag + d[:3]
        dq = 0.5 * _qmul(q, ca.vertcat(0, omega))
        if not lag:
            return ca.vertcat(v, a, dq)
        return ca.vertcat(v, a, dq, (u[1:] - omega) / tau)

    def rk4(x: ca.SX, h: ca.SX) -> ca.SX:
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    xn = x
    for _ in range(substeps):
        xn = rk4(xn, h / substeps)
    return ca.Function("mpc_model_step", [x, u, d, h], [xn], ["x", "u", "d", "h"], ["x_next"])


def substeps_for(h: float, rate_time_constant: tuple[float, float, float]) -> int:
    """RK4 substeps that keep each no longer than the shortest rate time constant."""
    taus = [tau for tau in rate_time_constant if tau > 0.0]
    return max(1, int(np.ceil(h / min(taus) - 1e-9))) if taus else 1


class MpcController:
    """Implements ``offboard.control.WindowController`` (and ``Controller`` through ``update``).

    ``solve_ms``: wall time of every ``command`` in ms; ``cpu_ms``: the CPU time of this
    thread in it (what the solve costs, without the time other processes held the core: on
    a loaded machine the two differ in the tail); ``iterations``: SQP (or IPOPT) iterations
    per solve — each list the newest ``config.timing_window`` entries at least and twice as
    many at most, oldest first; ``failures``: commands returned with ``ok=False`` (the Pilot
    flies its fallback then); ``prediction``: the plan of the last successful solve;
    ``compiled``: the shared library the problem's functions run from, None if interpreted.
    """

    name = "mpc"

    def __init__(self, params: VehicleParams = VehicleParams(), config: MpcConfig = MpcConfig()):
        if config.solver not in SOLVERS:
            raise ValueError(f"MpcConfig.solver must be one of {SOLVERS}, got {config.solver!r}")
        self.params = params
        self.config = config
        self.N = config.horizon
        self.nx = NX + 3 if config.rate_model else NX
        self._tau = np.asarray(config.rate_time_constant, dtype=float) if config.rate_model else np.zeros(3)
        c_lo, c_hi = params.thrust_min / params.mass, params.thrust_max / params.mass
        margin = config.thrust_margin * (c_hi - c_lo)
        self.thrust_bounds = (c_lo + margin, c_hi - margin)
        self.rate_bounds = np.asarray(params.body_rate_max, dtype=float)
        self.step = model_step_function(params, config.rate_time_constant, substeps_for(config.dt, config.rate_time_constant))
        self._rollout = self.step.mapaccum(self.N)
        self._offsets = np.arange(self.N + 1) * config.dt
        self.compiled = None
        self._build_solver()
        self._standalone_sampler: ReferenceSampler | None = None
        self.solve_ms: list[float] = []
        self.cpu_ms: list[float] = []
        self.iterations: list[int] = []
        self.failures = 0
        self._forced_failures = 0
        self.reset()

    @property
    def reference_grid(self) -> tuple[int, float]:
        """The window ``command`` takes: (intervals, spacing s) of a ``ReferenceSampler``,
        a half-interval grid (even rows the nodes, odd rows the interval midpoints)."""
        return 2 * self.N, 0.5 * self.config.dt

    # ------------------------------------------------------------------ construction
    def _x_index(self, k: int) -> slice:
        return slice(k * (self.nx + NU), k * (self.nx + NU) + self.nx)

    def _u_index(self, k: int) -> slice:
        return slice(k * (self.nx + NU) + self.nx, (k + 1) * (self.nx + NU))

    def _build_solver(self) -> None:
        cfg, N, nx = self.config, self.N, self.nx
        self._nw = N * (nx + NU) + nx
        w = ca.SX.sym("w", self._nw)
        # Parameters: reference states (N+1, nx), reference inputs (N, 4), disturbance (4),
        # square roots of the stage weights (state errors nx - 1, inputs 4), the terminal
        # scale's root.
        p = ca.SX.sym("p", (N + 1) * nx + N * NU + ND + nx - 1 + NU + 1)
        x_ref = lambda k: p[k * nx:(k + 1) * nx]  # noqa: E731
        u_ref = lambda k: p[(N + 1) * nx + k * NU:(N + 1) * nx + (k + 1) * NU]  # noqa: E731
        tail = (N + 1) * nx + N * NU
        d = p[tail:tail + ND]
        sqrt_x = p[tail + ND:tail + ND + nx - 1]
        sqrt_u = p[tail + ND + nx - 1:tail + ND + nx - 1 + NU]
        sqrt_terminal = p[-1]

        residuals, gaps = [], []
        for k in range(N + 1):
            xk, xr = w[self._x_index(k)], x_ref(k)
            e_q = _qmul(_qconj(xr[6:10]), xk[6:10])[1:]
            e = ca.vertcat(xk[:6] - xr[:6], e_q, xk[10:] - xr[10:])
            residuals.append((sqrt_terminal if k == N else 1.0) * sqrt_x * e)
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
        common = {"print_time": False, "error_on_fail": False}
        if cfg.solver == "ipopt":
            opts = {**common, "ipopt": {"print_level": 0, "sb": "yes", "tol": cfg.tol, "max_iter": 100}}
            plugin = "ipopt"
        else:
            qp = cfg.solver.removeprefix("sqp_")
            qp_opts: dict = {"error_on_fail": False}
            if qp == "hpipm":
                # speed_abs with residual tolerances a tenth of the SQP's (1e-5 by default;
                # HPIPM's own 1e-8 is far below what a plan re-solved 100 times a second
                # needs): a quarter less CPU per solve on the race-3 model loop, tracking
                # equal to 6 digits.
                tol = {f"res_{k}_max": 0.1 * cfg.tol for k in "gbdm"}
                qp_opts.update(N=N, nx=[nx] * (N + 1), nu=[NU] * N + [0], ng=[0] * (N + 1),
                               hpipm={"mode": "speed_abs", "iter_max": 50, "warm_start": 0, **tol})
            elif qp == "qrqp":
                qp_opts.update(print_iter=False, print_header=False)
            elif qp == "osqp":
                qp_opts.update(osqp={"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "polish": True})
            opts = {
                **common, "qpsol": qp, "qpsol_options": qp_opts, "max_iter": cfg.max_iter,
                "max_iter_ls": cfg.max_iter_ls, "tol_pr": cfg.tol, "tol_du": cfg.tol,
                "print_header": False, "print_iteration": False, "print_status": False,
            }
            plugin = "sqpmethod"
        self._solver = ca.nlpsol("mpc", plugin, nlp, {**opts, "hess_lag": hess, "oracle_options": {"cse": True}})
        if cfg.compile == "auto":
            name = f"agile_mpc_{cfg.solver}"
            self.compiled = compiled_library(self._solver, name)
            if self.compiled is not None:
                lib = str(self.compiled)
                self._solver = ca.nlpsol("mpc", plugin, lib, {**opts, "hess_lag": ca.external("nlp_hess_l", lib)})
        else:
            log.info("MPC: interpreted (compile = off)")

        self._u_lo = np.array([self.thrust_bounds[0], *(-self.rate_bounds)])
        self._u_hi = np.array([self.thrust_bounds[1], *self.rate_bounds])
        self._bind_buffers()

    def _bind_buffers(self) -> None:
        """The solver evaluated in place on numpy arrays this object owns (a casadi
        FunctionBuffer): no conversion to and from casadi matrices on every tick, which
        was a sixth of the solve. Inputs are written through the views below."""
        cfg, N, nx, solver = self.config, self.N, self.nx, self._solver
        self._args = {name: np.zeros(solver.nnz_in(i)) for i, name in enumerate(solver.name_in())}
        self._res = {name: np.zeros(solver.nnz_out(i)) for i, name in enumerate(solver.name_out())}
        self._buffer, self._evaluate = solver.buffer()
        for i, name in enumerate(solver.name_in()):
            self._buffer.set_arg(i, memoryview(self._args[name]))
        for i, name in enumerate(solver.name_out()):
            self._buffer.set_res(i, memoryview(self._res[name]))
        free = np.full(nx, np.inf)
        # Bounds: the first node is fixed to the measured state (written per solve).
        self._args["lbx"][:] = np.concatenate([np.tile(np.concatenate([-free, self._u_lo]), N), -free])
        self._args["ubx"][:] = np.concatenate([np.tile(np.concatenate([free, self._u_hi]), N), free])
        w0, p = self._args["x0"], self._args["p"]
        self._w0_stages = w0[:-nx].reshape(N, nx + NU)
        self._w0_last = w0[-nx:]
        tail = (N + 1) * nx + N * NU
        self._p_x = p[:(N + 1) * nx].reshape(N + 1, nx)
        self._p_u = p[(N + 1) * nx:tail].reshape(N, NU)
        self._p_d = p[tail:tail + ND]
        # The weights are parameters: written once here.
        state_w = np.concatenate([cfg.w_position, cfg.w_velocity, cfg.w_attitude, cfg.w_rates if self.nx > NX else []])
        p[tail + ND:tail + ND + nx - 1] = np.sqrt(state_w)
        p[tail + ND + nx - 1:-1] = np.sqrt(np.concatenate([[cfg.w_thrust], cfg.w_rates]))
        p[-1] = np.sqrt(cfg.terminal_scale)
        self._w_stages = self._res["x"][:-nx].reshape(N, nx + NU)

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        """Forget the warm start and the last plan."""
        self._plan_t: float | None = None
        self._plan_x: np.ndarray | None = None  # (N+1, nx)
        self._plan_u: np.ndarray | None = None  # (N, 4)

    def fail_next(self, count: int = 1) -> None:
        """Treat the next ``count`` solves as failed (fault injection, ``--fault solver_failure``)."""
        self._forced_failures += int(count)

    @property
    def last_solve_ms(self) -> float:
        return self.solve_ms[-1] if self.solve_ms else float("nan")

    @property
    def prediction(self) -> Prediction | None:
        """The predicted horizon of the last successful solve (copies), None before one."""
        if self._plan_t is None:
            return None
        return Prediction(t=self._plan_t + self._offsets, states=self._plan_x.copy(), inputs=self._plan_u.copy())

    def command(self, state: NavState, reference: Reference, disturbance: np.ndarray = NOMINAL_DISTURBANCE) -> RateCommand:
        """Command for the reference window ``reference`` (on ``reference_grid``, its first row
        at the time the state is valid) from ``state`` with the model disturbance
        ``[a_ext (3), k]``: the first interval's thrust and rates of the plan, the reference
        angular acceleration as feed-forward; ``ok=False`` (and the reference input) when
        the state is not finite or the solver fails."""
        start, cpu_start = time.perf_counter(), time.thread_time()
        finite = bool(np.all(np.isfinite(state.p)) and np.all(np.isfinite(state.v)) and np.all(np.isfinite(state.q))
                      and np.all(np.isfinite(state.omega)))
        u0 = None
        if finite and self._forced_failures == 0:
            u0 = self._solve(float(reference.t[0]), state, reference, np.asarray(disturbance, dtype=float))
        self._forced_failures = max(0, self._forced_failures - 1)
        ok = u0 is not None
        if not ok:
            self.failures += 1
            u0 = np.clip(np.concatenate([[reference.thrust[0]], reference.omega[0]]), self._u_lo, self._u_hi)
        self._keep(self.solve_ms, 1e3 * (time.perf_counter() - start))
        self._keep(self.cpu_ms, 1e3 * (time.thread_time() - cpu_start))
        return RateCommand(t=float(reference.t[0]), body_rates=u0[1:].copy(), thrust=float(u0[0]),
                           angular_accel=reference.omega_dot[0].copy(), ok=ok)

    def update(self, t: float, state: NavState, trajectory: Trajectory) -> RateCommand:
        """Stand-alone use without a Pilot (``Controller``): samples ``trajectory`` itself and
        plans on the nominal model (no disturbance estimate)."""
        if self._standalone_sampler is None or self._standalone_sampler.trajectory is not trajectory:
            self._standalone_sampler = ReferenceSampler(trajectory, *self.reference_grid, self.params.rotor_drag)
        return self.command(state, self._standalone_sampler.window(t))

    # ------------------------------------------------------------------ internals
    def _keep(self, samples: list, value: float) -> None:
        """Append ``value`` to a per-update list, trimmed back to the newest
        ``timing_window`` entries once it holds twice as many (amortised O(1) per append)."""
        samples.append(value)
        window = self.config.timing_window
        if len(samples) > 2 * window:
            del samples[:-window]

    def _x0(self, state: NavState, q_ref0: np.ndarray) -> np.ndarray:
        """Measured state with its quaternion in the reference's hemisphere (same rotation),
        and the measured body rate when the model carries it."""
        q = quat.normalize(state.q)
        q = q if q @ q_ref0 >= 0.0 else -q
        parts = [state.p, state.v, q] + ([state.omega] if self.nx > NX else [])
        return np.concatenate(parts)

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

    def _solve(self, t: float, state: NavState, ref: Reference, disturbance: np.ndarray) -> np.ndarray | None:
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
        if self.nx > NX:
            x_ref[:, 10:13] = ref.omega[::2]
        d = self._p_d
        d[:] = disturbance
        u_ref = self._p_u
        # Thrust the vehicle needs is the reference's over the estimated thrust scale; the
        # rate to command leads the rate wanted by the FC's lag (τ ω̇, zero without a model).
        u_ref[:, 0] = ref.thrust[1::2] / d[3]
        u_ref[:, 1:] = ref.omega[1::2] + self._tau * ref.omega_dot[1::2]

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
            if x_guess[0, 6:10] @ x0[6:10] < 0.0:
                x_guess[:, 6:10] *= -1.0
        nx = self.nx
        stages = self._w0_stages
        stages[:, :nx] = x_guess[:N]
        stages[0, :nx] = x0
        np.clip(u_guess, self._u_lo, self._u_hi, out=stages[:, nx:])
        self._w0_last[:] = x_guess[N]
        self._args["lbx"][:nx] = x0
        self._args["ubx"][:nx] = x0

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
        self._plan_x = np.vstack([self._w_stages[:, :nx], w[-nx:]])
        self._plan_u = self._w_stages[:, nx:].copy()
        # The plan holds u0 over a whole interval, but it is applied only until the next
        # tick: apply its feedback part on top of the instantaneous feed-forward. On the
        # reference this is the reference input itself, not the interval's best constant,
        # which would leave a steady error (7 mm on a 5 m/s circle).
        u_now = np.concatenate([[ref.thrust[0] / d[3]], ref.omega[0] + self._tau * ref.omega_dot[0]])
        return np.clip(self._plan_u[0] - u_ref[0] + u_now, self._u_lo, self._u_hi)
