"""The named trajectories of thesis §5.5.1, configured by ``LibraryConfig`` (the shipped
track is ``config/trajectories.toml``, which ``companion`` loads and validates).

``hover``: a fixed point. ``line``: rest-to-rest minimum-snap between two points.
``race`` (Trajectory 1, modes 1-3): the UZH Split-S track, minimum-snap through its gates
with per-mode limits. ``circle`` (Trajectory 2, modes 1-2): a horizontal circle with a
smooth speed ramp up from hover and back down.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .polynomial import TimeAllocation, plan_min_snap
from .trajectory import FlatOutputs, Trajectory

TRAJECTORY_NAMES = ("hover", "line", "race", "circle")

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class HoverConfig:
    position: Vec3 = field(default=(0.0, 0.0, 1.0), metadata={"range": (-1e4, 1e4), "unit": "m"})
    duration: float = field(default=10.0, metadata={"range": (0.1, 3600.0), "unit": "s"})
    yaw: float = field(default=0.0, metadata={"range": (-np.pi, np.pi), "unit": "rad"})


@dataclass(frozen=True)
class LineConfig:
    start: Vec3 = field(default=(5.0, 0.0, 1.0), metadata={"range": (-1e4, 1e4), "unit": "m"})
    end: Vec3 = field(default=(-5.0, 0.0, 1.0), metadata={"range": (-1e4, 1e4), "unit": "m"})
    v_max: float = field(default=2.0, metadata={"range": (0.1, 50.0), "unit": "m/s"})
    a_max: float = field(default=2.0, metadata={"range": (0.1, 100.0), "unit": "m/s^2"})
    yaw: float = field(default=0.0, metadata={"range": (-np.pi, np.pi), "unit": "rad"})


@dataclass(frozen=True)
class RaceMode:
    v_max: float = field(default=10.0, metadata={"range": (0.1, 50.0), "unit": "m/s"})
    a_max: float = field(default=20.0, metadata={"range": (0.1, 100.0), "unit": "m/s^2"})
    thrust_min: float = field(default=3.0, metadata={"range": (0.0, 9.0), "unit": "m/s^2"})


@dataclass(frozen=True)
class RaceConfig:
    start: Vec3 = field(default=(0.0, 0.0, 1.0), metadata={"range": (-1e4, 1e4), "unit": "m"})
    end: Vec3 = field(default=(0.0, 0.0, 1.0), metadata={"range": (-1e4, 1e4), "unit": "m"})
    gates: tuple[Vec3, ...] = field(default=(), metadata={"range": (-1e4, 1e4), "unit": "m"})
    heading_blend_speed: float = field(default=1.0, metadata={"range": (0.01, 20.0), "unit": "m/s"})
    # Altitude floor of the planned path (m): the gates are near the ground.
    z_min: float | None = field(default=0.5, metadata={"range": (-1e4, 1e4), "unit": "m"})
    # Collective-thrust ceiling of the plan (m/s², mass-normalised), None: unbounded.
    thrust_max: float | None = field(default=None, metadata={"range": (9.9, 200.0), "unit": "m/s^2"})
    modes: tuple[RaceMode, ...] = (RaceMode(),)


@dataclass(frozen=True)
class CircleMode:
    v_max: float = field(default=10.0, metadata={"range": (0.1, 50.0), "unit": "m/s"})
    ramp_time: float = field(default=3.0, metadata={"range": (0.1, 60.0), "unit": "s"})
    cruise_laps: float = field(default=1.0, metadata={"range": (0.0, 100.0)})


@dataclass(frozen=True)
class CircleConfig:
    center: Vec3 = field(default=(0.0, 0.0, 1.0), metadata={"range": (-1e4, 1e4), "unit": "m"})
    radius: float = field(default=5.0, metadata={"range": (0.1, 1e3), "unit": "m"})
    modes: tuple[CircleMode, ...] = (CircleMode(),)


@dataclass(frozen=True)
class LibraryConfig:
    hover: HoverConfig = HoverConfig()
    line: LineConfig = LineConfig()
    race: RaceConfig = RaceConfig()
    circle: CircleConfig = CircleConfig()


class HoverTrajectory(Trajectory):
    """Holding ``position`` (3,) world ENU at ``yaw`` for ``duration`` seconds."""

    name = "hover"

    def __init__(self, position: Vec3, duration: float, yaw: float = 0.0):
        self.position = np.asarray(position, dtype=float)
        self._duration = float(duration)
        self.yaw = float(yaw)

    @property
    def duration(self) -> float:
        return self._duration

    def flat(self, t: np.ndarray) -> FlatOutputs:
        n = len(t)
        zero3, zero = np.zeros((n, 3)), np.zeros(n)
        return FlatOutputs(
            t=t, p=np.tile(self.position, (n, 1)), v=zero3, a=zero3, j=zero3, s=zero3,
            yaw=np.full(n, self.yaw), yaw_rate=zero, yaw_acc=zero,
        )


# Septic smoothstep σ(u) (σ(0)=0, σ(1)=1, σ', σ'', σ''' zero at both ends, so speed,
# tangential acceleration, jerk and snap start and end smoothly) and its integral Σ(u).
_RAMP_INTEGRAL = np.polynomial.Polynomial([0, 0, 0, 0, 0, 7.0, -14.0, 10.0, -2.5])
_RAMP = [_RAMP_INTEGRAL.deriv(k) for k in range(5)]  # Σ, σ, σ', σ'', σ'''


class CircleTrajectory(Trajectory):
    """Counter-clockwise horizontal circle (world ENU) entered and left at rest at
    ``center + [radius, 0, 0]``.

    Arc length ℓ(t): speed ``v_max·σ(t/T_r)`` over the ramp-up, ``cruise_laps`` laps at
    ``v_max``, the mirror image down. Position and its derivatives are analytic in ℓ and
    its derivatives; yaw is the tangent heading θ + π/2 (θ = ℓ/r), so it is smooth at rest.
    """

    name = "circle"

    def __init__(self, center: Vec3, radius: float, v_max: float, ramp_time: float, cruise_laps: float):
        self.center = np.asarray(center, dtype=float)
        self.radius = float(radius)
        self.v_max = float(v_max)
        self.ramp_time = float(ramp_time)
        self.cruise_time = float(cruise_laps) * 2.0 * np.pi * self.radius / self.v_max

    @property
    def duration(self) -> float:
        return 2.0 * self.ramp_time + self.cruise_time

    def _arc(self, t: np.ndarray) -> np.ndarray:
        """ℓ and its first four time derivatives, (5, N)."""
        V, Tr, Tc = self.v_max, self.ramp_time, self.cruise_time
        scale = V * Tr / Tr ** np.arange(5)  # d^k/dt^k of V·Tr·Σ(t/Tr) = V·Tr^(1-k)·Σ^(k)
        up = np.stack([p(np.clip(t / Tr, 0.0, 1.0)) for p in _RAMP]) * scale[:, None]
        u_down = np.clip((self.duration - t) / Tr, 0.0, 1.0)
        # Ramp-down: ℓ = L − V·Tr·Σ((T − t)/Tr); each derivative flips sign once more.
        down = np.stack([p(u_down) for p in _RAMP]) * (scale * -((-1.0) ** np.arange(5)))[:, None]
        down[0] += V * (Tr + Tc)
        cruise = np.zeros((5, len(t)))
        cruise[0] = V * (0.5 * Tr + (t - Tr))
        cruise[1] = V
        return np.where(t < Tr, up, np.where(t > Tr + Tc, down, cruise))

    def flat(self, t: np.ndarray) -> FlatOutputs:
        l0, l1, l2, l3, l4 = self._arc(t)
        r = self.radius
        th = l0 / r
        u = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], axis=-1)  # radial
        ut = np.stack([-np.sin(th), np.cos(th), np.zeros_like(th)], axis=-1)  # tangential
        col = lambda x: x[:, None]  # noqa: E731
        v = col(l1) * ut
        a = col(l2) * ut - col(l1**2 / r) * u
        j = col(l3 - l1**3 / r**2) * ut - col(3.0 * l1 * l2 / r) * u
        s = col(l4 - 6.0 * l1**2 * l2 / r**2) * ut - col((4.0 * l1 * l3 + 3.0 * l2**2) / r - l1**4 / r**3) * u
        return FlatOutputs(
            t=t, p=self.center + r * u, v=v, a=a, j=j, s=s,
            yaw=th + 0.5 * np.pi, yaw_rate=l1 / r, yaw_acc=l2 / r,
        )


@lru_cache(maxsize=16)
def _plan_race(race: RaceConfig, mode: RaceMode) -> Trajectory:
    waypoints = np.array([race.start, *race.gates, race.end])
    alloc = TimeAllocation(
        v_max=mode.v_max, a_max=mode.a_max, thrust_min=mode.thrust_min, heading_blend_speed=race.heading_blend_speed,
        z_min=race.z_min, thrust_max=race.thrust_max,
    )
    return plan_min_snap(waypoints, alloc, yaw=None, name="race")


def _with_overrides(cfg, overrides: dict):
    """``cfg`` with the fields named in ``overrides`` replaced (others left for the caller)."""
    names = {f.name for f in dataclasses.fields(cfg)}
    return dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if k in names})


def _pick_mode(modes: tuple, mode: int, name: str):
    if not 1 <= mode <= len(modes):
        raise ValueError(f"{name}: mode {mode} not in 1..{len(modes)}")
    return modes[mode - 1]


def make_trajectory(name: str, mode: int = 1, config: LibraryConfig | None = None, **overrides) -> Trajectory:
    """A named trajectory (``TRAJECTORY_NAMES``) or an rpg-format CSV file (``*.csv``).

    ``overrides`` replace fields of the trajectory's config or of its mode (e.g.
    ``make_trajectory("circle", 2, radius=4.0)``, ``make_trajectory("race", 1, v_max=8.0)``).
    Every trajectory starts and ends at rest.
    """
    cfg = config or LibraryConfig()
    if name.endswith(".csv"):
        from .csvtraj import load_csv

        return load_csv(name)
    if name == "hover":
        c, modes = _with_overrides(cfg.hover, overrides), (None,)
    elif name == "line":
        c, modes = _with_overrides(cfg.line, overrides), (None,)
    elif name == "race":
        c = _with_overrides(cfg.race, overrides)
        if not c.gates:
            raise ValueError("race: no gates configured; pass the LibraryConfig of config/trajectories.toml")
        modes = c.modes
    elif name == "circle":
        c = _with_overrides(cfg.circle, overrides)
        modes = c.modes
    else:
        raise ValueError(f"unknown trajectory {name!r}; known: {', '.join(TRAJECTORY_NAMES)} or a .csv file")
    m = _pick_mode(modes, mode, name)
    used = {f.name for f in dataclasses.fields(c)} | ({f.name for f in dataclasses.fields(m)} if m else set())
    unknown = set(overrides) - used
    if unknown:
        raise TypeError(f"{name}: unknown override(s) {sorted(unknown)}; accepted: {sorted(used)}")
    if m is not None:
        m = _with_overrides(m, overrides)
    if name == "hover":
        return HoverTrajectory(c.position, c.duration, c.yaw)
    if name == "line":
        return plan_min_snap(np.array([c.start, c.end]), TimeAllocation(v_max=c.v_max, a_max=c.a_max), yaw=c.yaw, name="line")
    if name == "race":
        return _plan_race(c, m)
    return CircleTrajectory(c.center, c.radius, m.v_max, m.ramp_time, m.cruise_laps)
