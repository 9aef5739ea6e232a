"""Closed-loop lockstep flights through the whole stack: world, FC, sensors, EKF, controllers,
driven by the companion core as on the vehicle (ground, alignment, arming, take-off)."""
import json
from dataclasses import replace

import numpy as np
import pytest

from companion.cli import main
from companion.experiments import load_settings, make_pilot
from companion.flight import MissionConfig
from estimator import AttitudeSample, GnssFix, MagSample
from companion.experiments import make_trajectory
from companion.lockstep import LockstepConfig, flight_metrics, fly

DESIGN_KEYS = {
    f"{kind}_{axis}_rmse_m" for kind in ("tracking", "estimation") for axis in ("x", "y", "z", "position", "position3d")
} | {
    f"{kind}_{axis}_rmse_deg" for kind in ("tracking", "estimation") for axis in ("roll", "pitch", "yaw", "attitude", "attitude_geodesic")
} | {"mpc_solve_ms_median", "mpc_solve_ms_p99", "mpc_solve_ms_max", "completed", "crashed", "wall_s",
     "ref_avg_velocity_mps", "ref_max_velocity_mps", "ref_max_acceleration_mps2", "ref_max_rate_dps", "ref_duration_s"}


def _fly(trajectory, controller, state="truth", delay=0.0, compensate=True, seed=0):
    s = load_settings()
    sim = replace(s.sim, gnss=replace(s.sim.gnss, latency=delay))
    s = replace(s, sim=sim, estimator=replace(s.estimator, gnss_latency_s=delay if compensate else 0.0))
    latency = {GnssFix: s.estimator.gnss_latency_s, MagSample: 0.0, AttitudeSample: 0.0}
    log = fly(trajectory, sim, make_pilot(controller, s), estimator_latency=latency,
              state_source=state, seed=seed, config=LockstepConfig(keep_measurements=False))
    return flight_metrics(log, trajectory)


@pytest.fixture(scope="module")
def hover():
    return make_trajectory("hover")


def test_geometric_truth_hover_holds_within_a_centimetre(hover):
    m = _fly(hover, "geometric")
    assert m["completed"] and not m["crashed"]
    assert m["tracking_position_rmse_m"] < 0.01


def test_mpc_beats_geometric_on_a_fast_circle():
    circle = make_trajectory("circle", 2)
    geo, mpc = _fly(circle, "geometric"), _fly(circle, "mpc")
    assert geo["completed"] and mpc["completed"]
    assert mpc["tracking_position_rmse_m"] < 0.5 * geo["tracking_position_rmse_m"]
    assert mpc["tracking_position_rmse_m"] < 0.03


def test_ekf_in_the_loop_with_gnss_delay_hovers(hover):
    m = _fly(hover, "mpc", state="ekf", delay=0.4)
    assert m["completed"]
    assert m["tracking_position_rmse_m"] < 0.03
    assert m["estimation_position_rmse_m"] < 0.025
    assert m["estimation_roll_rmse_deg"] < 0.5 and m["estimation_pitch_rmse_deg"] < 0.5


def test_delay_compensation_is_what_keeps_the_estimate_right():
    line = make_trajectory("line")
    good = _fly(line, "geometric", delay=0.4, compensate=True)
    bad = _fly(line, "geometric", delay=0.4, compensate=False)
    assert good["estimation_position_rmse_m"] < 0.03
    assert bad["estimation_position_rmse_m"] > 3.0 * good["estimation_position_rmse_m"]


def test_cli_prints_the_design_keys(capsys):
    assert main(["fly", "--trajectory", "hover", "--controller", "geometric", "--state", "ekf", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert DESIGN_KEYS <= result.keys()
    assert main(["trajectory", "circle", "--mode", "2", "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert set(stats) == {"avg_velocity_mps", "max_velocity_mps", "max_acceleration_mps2", "max_rate_dps", "duration_s"}
    assert 0.9 <= stats["max_velocity_mps"] / 13.39 <= 1.1


def test_cli_rejects_bad_noise_override_with_a_message(capsys):
    assert main(["estimate", "--trajectory", "hover", "--noise", "gnss.rate_hz=-3", "--json"]) == 2
    err = capsys.readouterr().err
    assert "gnss.rate_hz" in err and "out of range" in err


@pytest.mark.parametrize("mode", [2, 3])
def test_geometric_baseline_flies_the_race_through_its_split_s(mode):
    # The Split-S flies inverted: a controller working in a yaw chart would flip there.
    m = _fly(make_trajectory("race", mode), "geometric")
    assert m["completed"] and not m["crashed"]
    assert m["tracking_position_rmse_m"] < 0.10


def test_plot_option_writes_the_figures(tmp_path, capsys):
    assert main(["estimate", "--trajectory", "hover", "--plot", str(tmp_path), "--json"]) == 0
    names = {p.name for p in tmp_path.glob("*.png")}
    assert {"trajectory_3d.png", "estimation_position.png", "estimation_error.png", "estimation_attitude.png"} <= names
    assert all(p.stat().st_size > 10_000 for p in tmp_path.glob("*.png"))


def test_solver_failures_are_flown_on_the_fallback_and_counted():
    s = load_settings()
    pilot = make_pilot("mpc", s, with_estimator=False)
    circle = make_trajectory("circle", 1)
    original = pilot.controller.command
    calls = {"n": 0}

    def command(state, reference, disturbance):
        calls["n"] += 1
        if calls["n"] == 400:  # half a second of failed solves, mid-circle at speed
            pilot.controller.fail_next(50)
        return original(state, reference, disturbance)

    pilot.controller.command = command
    log = fly(circle, s.sim, pilot, config=LockstepConfig(keep_measurements=False))
    m = flight_metrics(log, circle)
    assert m["completed"] and m["controller_fallbacks"] >= 50
    assert log.pilot_counters["solver_failure"] == 50
    assert m["tracking_position_rmse_m"] < 0.05


def test_race_3_on_the_ekf_survives_a_heavier_vehicle_than_configured():
    s = load_settings(world_overrides=["mass=0.935"])  # the world is 10 % heavier than the model
    sim = replace(s.sim, gnss=replace(s.sim.gnss, latency=0.4))
    s = replace(s, sim=sim, estimator=replace(s.estimator, gnss_latency_s=0.4))
    race = make_trajectory("race", 3)
    log = fly(race, sim, make_pilot("mpc", s), estimator_latency={GnssFix: 0.4},
              state_source="ekf", config=LockstepConfig(keep_measurements=False))
    m = flight_metrics(log, race)
    assert m["completed"] and m["tracking_position_rmse_m"] < 0.05


def test_cli_takes_a_csv_trajectory_it_exported(tmp_path, capsys):
    out = tmp_path / "circle.csv"
    assert main(["trajectory", "circle", "--mode", "1", "--csv", str(out), "--json"]) == 0
    original = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert main(["trajectory", str(out), "--json"]) == 0
    loaded = json.loads(capsys.readouterr().out)
    assert loaded["max_velocity_mps"] == pytest.approx(original["max_velocity_mps"], rel=0.01)
    assert main(["trajectory", str(tmp_path / "missing.csv")]) == 2


def test_every_flight_starts_on_the_ground_arms_and_takes_off_like_the_vehicle(hover):
    s = load_settings()
    log = fly(hover, s.sim, make_pilot("mpc", s, with_estimator=False), config=LockstepConfig(keep_measurements=False))
    kinds = [e["kind"] for e in log.phase_events]
    assert kinds[:5] == ["aligning", "ready", "arming", "takeoff", "flying"]
    assert log.p[0, 2] < 0.05 and log.fc_mode[0] == -1  # on the ground, disarmed
    # The FC entered offboard only after the idle stream ran, then climbed to the start.
    first_offboard = int(np.flatnonzero(log.fc_mode == 1)[0])
    assert log.tau[first_offboard] < -MissionConfig().settle_s and abs(log.p[first_offboard, 2]) < 0.05
    assert abs(log.p[np.searchsorted(log.tau, 0.0), 2] - 1.0) < 0.01
    assert flight_metrics(log, hover)["completed"]


def test_a_vehicle_armed_before_the_companion_starts_is_refused_and_never_flown(hover):
    s = load_settings()
    log = fly(hover, s.sim, make_pilot("mpc", s, with_estimator=False), armed_at_start=True,
              config=LockstepConfig(keep_measurements=False))
    [refusal] = log.events
    assert refusal["source"] == "companion" and refusal["action"] == "fc" and "already armed" in refusal["reason"]
    assert not log.commanded.any() and not (log.fc_mode == 1).any()  # never a setpoint, never offboard
    assert set(log.phase) <= {"waiting", "failsafe"} and log.t[-1] >= 1.0
    assert not flight_metrics(log, hover)["completed"]
