"""Trajectories: flatness, minimum-snap planning, the named library, statistics, CSV."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from estimator import quaternion as quat
from offboard import (
    GRAVITY,
    FlatOutputs,
    Trajectory,
    TimeAllocation,
    export_csv,
    load_csv,
    plan_min_snap,
    reference_from_flat,
    trajectory_statistics,
    twist_yaw,
)
from offboard.csvtraj import read_columns
from companion.experiments import make_trajectory
from companion.trajectories import PLANNED_ONCE

# Real trajectories live beside the project, never inside it (../shared/data).
DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "trajectories"
AOS = DATA / "aos_traj.csv"
E_Z = np.array([0.0, 0.0, 1.0])


class _Analytic(Trajectory):
    """Test trajectory with closed-form flat outputs: p(t) = p0 + a0 t²/2 + a sinusoid, yaw
    a sinusoid. With a0 = (4, 0, -g) the thrust vector is horizontal along the heading at
    t = 0 (pitch 90°) and sweeps around it."""

    def __init__(self, a0, amp=(0.5, 0.8, 0.6), w=(3.0, 2.0, 2.5), yaw_amp=0.4, duration=2.0):
        self.a0, self.amp, self.w = np.asarray(a0, float), np.asarray(amp), np.asarray(w)
        self.yaw_amp, self._duration = yaw_amp, duration

    @property
    def duration(self) -> float:
        return self._duration

    def flat(self, t):
        tt = t[:, None]
        A, W = self.amp, self.w
        sin, cos = np.sin(W * tt), np.cos(W * tt)
        p = 0.5 * self.a0 * tt**2 + A * sin
        v = self.a0 * tt + A * W * cos
        a = self.a0 + -A * W**2 * sin
        j = -A * W**3 * cos
        s = A * W**4 * sin
        return FlatOutputs(
            t=t, p=p, v=v, a=a, j=j, s=s,
            yaw=self.yaw_amp * np.sin(1.5 * t), yaw_rate=1.5 * self.yaw_amp * np.cos(1.5 * t),
            yaw_acc=-2.25 * self.yaw_amp * np.sin(1.5 * t),
        )


def _rk4_attitude(traj: Trajectory, t0: float, t1: float, h: float):
    """Integrate q̇ = ½ q ⊗ [0, ω] and v̇ = R(q) c e_z − g e_z from the reference at t0.
    Returns times, q, v along the way."""
    n = int(round((t1 - t0) / h))
    times = t0 + h * np.arange(n + 1)
    half = times[:-1] + 0.5 * h
    ref = traj.sample(times)
    mid = traj.sample(half)

    def f(q, omega, c):
        qd = 0.5 * quat.multiply(q, np.concatenate([[0.0], omega]))
        acc = quat.rotate(q, c * E_Z) - GRAVITY * E_Z
        return qd, acc

    q, v = ref.q[0].copy(), ref.v[0].copy()
    qs, vs = [q], [v]
    for k in range(n):  # a test integrator, not a sampling path
        k1q, k1v = f(q, ref.omega[k], ref.thrust[k])
        k2q, k2v = f(q + 0.5 * h * k1q, mid.omega[k], mid.thrust[k])
        k3q, k3v = f(q + 0.5 * h * k2q, mid.omega[k], mid.thrust[k])
        k4q, k4v = f(q + h * k3q, ref.omega[k + 1], ref.thrust[k + 1])
        q = q + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
        q = q / np.linalg.norm(q)
        v = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        qs.append(q)
        vs.append(v)
    return times, np.array(qs), np.array(vs), ref


@pytest.mark.parametrize(
    "make",
    [
        lambda: _Analytic(a0=(4.0, 0.0, -GRAVITY)),
        lambda: make_trajectory("circle", 2),
        lambda: make_trajectory("race", 2),
    ],
    ids=["pitch90", "circle2", "race2"],
)
def test_flatness_integrates_back_to_the_trajectory(make):
    traj = make()
    t0 = 0.0 if traj.duration < 5.0 else 0.3 * traj.duration
    times, q, v, ref = _rk4_attitude(traj, t0, t0 + 1.5, 5e-4)
    # Attitude integrated from the body rates stays on the reference attitude...
    assert np.degrees(quat.angle_between(q, ref.q)).max() < 0.2
    # ...its thrust reproduces the acceleration, and integrating that the velocity.
    acc = quat.rotate(q, ref.thrust[:, None] * E_Z) - GRAVITY * E_Z
    assert np.abs(acc - ref.a).max() < 0.05
    assert np.abs(v - ref.v).max() < 0.01
    # ω̇ is the time derivative of ω (central difference).
    h = 1e-5
    tc = times[1:-1:37]
    dw = (traj.sample(tc + h).omega - traj.sample(tc - h).omega) / (2 * h)
    wd = traj.sample(tc).omega_dot
    assert np.abs(dw - wd).max() < 1e-3 * max(1.0, np.abs(wd).max())


def test_flatness_at_pitch_90_is_finite_and_consistent():
    traj = _Analytic(a0=(4.0, 0.0, -GRAVITY), amp=(0.0, 0.0, 0.0), yaw_amp=0.0)
    ref = traj.sample(np.array([0.0, 0.5]))
    # Thrust horizontal along the heading: the body z axis is world x, the nose points down.
    assert np.all(np.isfinite(ref.q)) and np.all(np.isfinite(ref.omega))
    np.testing.assert_allclose(quat.rotate(ref.q[0], E_Z), [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(quat.rotate(ref.q[0], [1.0, 0.0, 0.0]), [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(ref.thrust, 4.0)
    np.testing.assert_allclose(twist_yaw(ref.q), 0.0, atol=1e-12)
    # Sideways horizontal thrust (roll 90°) and an arbitrary yaw invert exactly too.
    t = np.array([0.0])
    flat = FlatOutputs(
        t=t, p=np.zeros((1, 3)), v=np.zeros((1, 3)), a=np.array([[0.0, -3.0, -GRAVITY]]),
        j=np.array([[1.0, 2.0, 3.0]]), s=np.zeros((1, 3)),
        yaw=np.array([2.5]), yaw_rate=np.array([0.3]), yaw_acc=np.array([0.0]),
    )
    r = reference_from_flat(flat)
    np.testing.assert_allclose(quat.rotate(r.q[0], E_Z), [0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(twist_yaw(r.q), 2.5, atol=1e-12)
    # Free fall (no thrust): finite, level attitude and zero rates rather than NaN.
    ff = FlatOutputs(**{**flat.__dict__, "a": np.array([[0.0, 0.0, -GRAVITY]])})
    r = reference_from_flat(ff)
    assert np.all(np.isfinite(r.q)) and np.all(np.isfinite(r.omega)) and np.all(np.isfinite(r.omega_dot))
    assert r.thrust[0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("name,mode", [("line", 1), ("race", 1), ("race", 3), ("circle", 1), ("circle", 2), ("hover", 1)])
def test_trajectories_start_and_end_at_rest(name, mode):
    traj = make_trajectory(name, mode)
    ref = traj.sample(np.array([0.0, traj.duration]))
    # The race is flown from its cached rpg CSV (10 ms samples, 10 digits): its jerk is
    # interpolated, not the plan's exact zero.
    tol = {"j": 0.02, "omega": 2e-3} if name in PLANNED_ONCE else {}
    for field in ("v", "a", "j", "omega"):
        assert np.abs(getattr(ref, field)).max() < tol.get(field, 1e-6), field
    np.testing.assert_allclose(ref.thrust, GRAVITY, atol=1e-6)


def test_race_passes_its_waypoints_and_line_its_ends():
    race = make_trajectory("race", 1)
    from companion.experiments import library_config

    cfg = library_config().race
    wp = np.array([cfg.start, *cfg.gates, cfg.end])
    # Every gate is passed (the planner may add waypoints of its own to stay above ground);
    # the race flies from its cached 10 ms CSV, sampled here between its rows too.
    p = race.sample(race.times(0.001)).p
    assert np.all(np.min(np.linalg.norm(p[None] - wp[:, None], axis=-1), axis=1) < 0.02)
    assert p[:, 2].min() >= cfg.z_min - 1e-6
    line = make_trajectory("line")
    np.testing.assert_allclose(line.sample(np.array([0.0, line.duration])).p, [[5, 0, 1], [-5, 0, 1]], atol=1e-9)
    np.testing.assert_allclose(make_trajectory("hover").sample(3.0).p, [[0.0, 0.0, 1.0]])


def test_min_snap_is_smooth_and_meets_its_limits():
    wp = np.array([[0.0, 0.0, 1.0], [3.0, 2.0, 2.0], [6.0, -1.0, 1.5], [2.0, -4.0, 1.0]])
    traj = plan_min_snap(wp, TimeAllocation(v_max=4.0, a_max=6.0))
    ref = traj.sample(traj.times(0.001))
    speed, acc = np.linalg.norm(ref.v, axis=1), np.linalg.norm(ref.a, axis=1)
    assert speed.max() <= 4.0 * 1.01 and acc.max() <= 6.0 * 1.01
    # The active limit is touched, not merely respected.
    assert max(speed.max() / 4.0, acc.max() / 6.0) > 0.98
    # Snap is continuous across interior waypoints (the min-snap optimum is C⁶ there).
    k = traj.waypoint_times[1:-1]
    left, right = traj.flat(k - 1e-9), traj.flat(k + 1e-9)
    np.testing.assert_allclose(left.s, right.s, atol=1e-4)
    np.testing.assert_allclose(left.yaw_acc, right.yaw_acc, atol=1e-6)


# Thesis Table 14 (race) and 15 (circle): (max velocity, max acceleration).
TABLE = {("race", 1): (11.72, 21.52), ("race", 2): (16.47, 30.23), ("race", 3): (19.14, 37.97),
         ("circle", 1): (9.99, 20.57), ("circle", 2): (13.39, 35.98)}


@pytest.mark.parametrize("name,mode", list(TABLE))
def test_statistics_match_the_thesis_tables(name, mode):
    st = trajectory_statistics(make_trajectory(name, mode), dt=0.002)
    v_max, a_max = TABLE[(name, mode)]
    assert st["max_velocity_mps"] == pytest.approx(v_max, rel=0.10)
    assert st["max_acceleration_mps2"] == pytest.approx(a_max, rel=0.15)
    assert 0.3 * v_max < st["avg_velocity_mps"] < v_max
    assert set(st) == {"avg_velocity_mps", "max_velocity_mps", "max_acceleration_mps2", "max_rate_dps", "duration_s"}


def test_make_trajectory_overrides_and_errors():
    assert make_trajectory("circle", 1, radius=3.0).radius == 3.0
    slow = trajectory_statistics(make_trajectory("line", v_max=1.0), dt=0.01)
    assert slow["max_velocity_mps"] == pytest.approx(1.0, rel=0.01)
    with pytest.raises(ValueError):
        make_trajectory("race", 4)
    with pytest.raises(ValueError):
        make_trajectory("spiral")
    with pytest.raises(TypeError):
        make_trajectory("circle", 1, nonsense=1.0)


def test_csv_round_trip(tmp_path):
    traj = make_trajectory("circle", 2)
    path = tmp_path / "circle.csv"
    export_csv(traj, path, dt=0.01)
    cols = read_columns(path)
    assert list(cols) == "t,p_x,p_y,p_z,q_w,q_x,q_y,q_z,v_x,v_y,v_z,w_x,w_y,w_z,a_lin_x,a_lin_y,a_lin_z,a_rot_x,a_rot_y,a_rot_z,u_1,u_2,u_3,u_4,jerk_x,jerk_y,jerk_z,snap_x,snap_y,snap_z".split(",")
    # Rotor thrusts carry the vehicle: their sum is m·c.
    np.testing.assert_allclose(cols["u_1"] + cols["u_2"] + cols["u_3"] + cols["u_4"], 0.85 * traj.sample(cols["t"]).thrust, rtol=1e-6)
    back = load_csv(path)
    assert back.duration == pytest.approx(traj.duration, abs=0.01)
    t = np.linspace(0.0, back.duration, 777)
    a, b = traj.sample(t), back.sample(t)
    assert np.abs(a.p - b.p).max() < 1e-3
    assert np.abs(a.v - b.v).max() < 1e-2
    assert np.abs(a.a - b.a).max() < 0.05
    assert np.degrees(quat.angle_between(a.q, b.q)).max() < 0.2


def test_csv_reads_column_subsets_in_any_order(tmp_path):
    traj = make_trajectory("line")
    ref = traj.sample(traj.times(0.01))
    path = tmp_path / "subset.csv"
    np.savetxt(path, np.column_stack([ref.p[:, 2], ref.t, ref.p[:, 0], ref.p[:, 1]]), delimiter=",", header="p_z,t,p_x,p_y", comments="")
    back = load_csv(path)
    t = np.linspace(0.5, traj.duration - 0.5, 200)
    a, b = traj.sample(t), back.sample(t)
    assert np.abs(a.p - b.p).max() < 1e-4
    assert np.abs(a.v - b.v).max() < 1e-3
    assert np.abs(a.a - b.a).max() < 1e-2


@pytest.mark.skipif(not AOS.exists(), reason="shared trajectory data not available")
def test_reads_the_real_time_optimal_split_s_trajectory():
    traj = load_csv(AOS)
    st = trajectory_statistics(traj)
    # README: 17.91 s, avg / max speed 12.1 / 20.1 m/s, max accel 37.4 m/s², q-derived
    # body-rate peaks near 1340 °/s.
    assert st["duration_s"] == pytest.approx(17.91, abs=0.01)
    assert st["avg_velocity_mps"] == pytest.approx(12.1, abs=0.2)
    assert st["max_velocity_mps"] == pytest.approx(20.1, abs=0.2)
    assert st["max_acceleration_mps2"] == pytest.approx(37.4, abs=1.0)
    assert 600.0 < st["max_rate_dps"] < 2000.0
    cols = read_columns(AOS)
    ref = traj.sample(cols["t"])
    np.testing.assert_allclose(ref.p, np.column_stack([cols["p_x"], cols["p_y"], cols["p_z"]]), atol=2e-3)
    # Our attitude (from a and the file's yaw) is the file's attitude outside its glitches.
    q_file = np.column_stack([cols["q_w"], cols["q_x"], cols["q_y"], cols["q_z"]])
    inside = (cols["t"] > 0.35) & (cols["t"] < cols["t"][-1] - 0.05)
    err = np.degrees(quat.angle_between(q_file[inside], ref.q[inside]))
    assert np.median(err) < 1.0
    # Glitches do not reach the yaw rate.
    assert np.degrees(np.abs(traj.flat(traj.times(0.001)).yaw_rate)).max() < 1500.0


def test_race_plan_stays_within_the_thrust_ceiling():
    from companion.experiments import library_config

    ceiling = library_config().race.thrust_max
    for mode in (2, 3):
        ref = make_trajectory("race", mode).sample(np.arange(0.0, 25.0, 0.002))
        # The allocation checks the limit on a sampled grid; between samples it may pass by a hair.
        assert ref.thrust.max() <= ceiling * 1.001
