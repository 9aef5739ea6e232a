"""companion sweep: ladder, search and report, with a fake evaluation instead of flights."""
from __future__ import annotations

import io
import json
import math
from collections.abc import Sequence

import pytest

from companion.experiments import load_settings
from companion.report import to_json
from companion.sweep import (
    LADDER_RATIO, TRACKING_LIMIT_M, FlightSpec, Progress, fly_case, make_plan, passed, run_sweep, search, sweep_table,
)


def flight(rmse: float, crashed: bool = False) -> dict:
    return {"tracking_position_rmse_m": rmse, "tracking_position3d_rmse_m": rmse, "estimation_position_rmse_m": 0.01,
            "estimation_attitude_rmse_deg": 0.1, "completed": not crashed, "crashed": crashed, "wall_s": 1.0}


class Fake:
    """RMSE growing exponentially with λ, crossing the limit at ``boundary``; records batches."""

    def __init__(self, boundary: float, crash_above: float = math.inf) -> None:
        self.boundary, self.crash_above, self.batches = boundary, crash_above, []

    def __call__(self, levels: Sequence[float]) -> list[dict]:
        self.batches.append(list(levels))
        return [flight(TRACKING_LIMIT_M * math.exp(3.0 * (x - self.boundary)), crashed=x > self.crash_above)
                for x in levels]


@pytest.fixture(scope="module")
def settings():
    return load_settings()


@pytest.mark.parametrize("scenario", [1, 2, 3])
def test_ladder_hits_thesis_maximum_in_sqrt2_steps(settings, scenario):
    plan = make_plan(scenario, settings)
    ladder = plan.ladder()
    assert ladder[0] == 0.0 and 1.0 in ladder and ladder[-1] == pytest.approx(plan.cap)
    for ch in (c for c in plan.channels if c.ramped):
        sig = [plan.sigma(ch, x) for x in ladder]
        assert sig[0] == pytest.approx(plan.original[ch.name])
        assert max(b / a for a, b in zip(sig, sig[1:])) <= LADDER_RATIO * (1 + 1e-9)


def test_overrides_stay_in_the_accepted_range(settings):
    # Scenario 1 ends at 1 rad/s, the top of the gyro range: the cap must not step past it.
    plan = make_plan(1, settings)
    assert plan.cap == pytest.approx(1.0)
    items = dict(o.split("=") for o in plan.overrides(plan.cap, settings))
    assert float(items["imu.gyro_noise"]) <= 1.0
    # The FC samples the same gyro 2.5x as often as the IMU stream averages it.
    assert float(items["fc.gyro_noise"]) == pytest.approx(float(items["imu.gyro_noise"]) * math.sqrt(2.5))
    assert float(items["attitude.noise"]) == pytest.approx(math.radians(20.0))
    load_settings(sim_overrides=list(plan.overrides(plan.cap, settings)))
    assert make_plan(2, settings).overrides(1.0, settings) == ("gnss.noise=[0.5,0.5,0.5]",)


def test_search_brackets_the_boundary_and_flies_the_thesis_maximum():
    ladder = [k / 10 for k in range(21)]
    fake = Fake(boundary=0.537)
    found = search(fake, ladder, steps=3, jobs=2)
    assert found.max_level < 0.537 <= found.first_fail
    # Three 3-sections of one 0.1 rung.
    assert found.first_fail - found.max_level == pytest.approx(0.1 / 27)
    assert all(len(b) <= 2 for b in fake.batches)
    assert 1.0 in found.results  # the leeway check, flown although the ladder stopped at 0.6
    # The scan stops with the batch holding the first failure (0.6, 0.7).
    assert max(x for b in fake.batches[:-1] for x in b if x in ladder) == pytest.approx(0.7)


def test_search_plain_bisection_with_one_job_and_crash_is_failure():
    found = search(Fake(boundary=5.0, crash_above=0.3), [0.0, 0.25, 0.5, 0.75, 1.0], steps=4, jobs=1)
    assert found.max_level < 0.3 <= found.first_fail
    assert found.first_fail - found.max_level == pytest.approx(0.25 / 16)


def test_search_capped_and_failing_at_table8():
    capped = search(Fake(boundary=10.0), [0.0, 0.5, 1.0, 1.5], steps=2, jobs=3)
    assert (capped.max_level, capped.first_fail, len(capped.results)) == (1.5, None, 4)
    broken = search(Fake(boundary=-1.0), [0.0, 0.5, 1.0], steps=2, jobs=1)
    assert broken.max_level is None and broken.first_fail == 0.0 and sorted(broken.results) == [0.0, 1.0]


def test_report_table_and_json(settings):
    summary, plan = run_sweep(3, FlightSpec(), steps=2, jobs=2, evaluate=Fake(boundary=0.8))
    data = json.loads(to_json(summary))
    assert data["scenario"] == 3 and data["cases"] == len(data["case_level"]) == len(data["case_passed"])
    assert data["thesis_max_gyro_noise_dps"] == pytest.approx(42.97, abs=0.01)
    assert data["thesis_max_accel_noise_mps2"] == 1.25
    assert data["original_gyro_noise_dps"] == pytest.approx(1.0)
    assert data["max_accel_noise_mps2"] < 1.25 and data["tracking_position_rmse_m_at_max"] <= TRACKING_LIMIT_M
    assert data["tracking_position_rmse_m_at_thesis_max"] > TRACKING_LIMIT_M and not data["passed_at_thesis_max"]
    assert not data["capped"]
    # GNSS and attitude σ follow the simulator; the IMU densities stay the preset's.
    assert data["estimator_gnss_sigma_m_at_thesis_max"] == pytest.approx(0.01)
    # Told its IMU the way an integrator configures one (FlightSpec.datasheet).
    assert data["estimator_gyro_noise_ratio_at_thesis_max"] == pytest.approx(1.0)
    table = sweep_table(summary, plan)
    assert "Scenario 3" in table and "42.97 °/s" in table and "Acceleration (raised)" in table
    assert table.count("λ=") == data["cases"]


def test_progress_bar_reaches_full():
    out = io.StringIO()
    bar = Progress(4, "sweep 1", stream=out, width=10)
    for _ in range(5):
        bar.step("λ=0.1 0.05 m")
    bar.close()
    assert out.getvalue().endswith("\n") and "[##########] 5/5" in out.getvalue()


def test_a_refused_flight_is_a_failed_case_named_in_the_table():
    def evaluate(levels: Sequence[float]) -> list[dict]:
        refused = {**flight(0.0), "tracking_position_rmse_m": None, "completed": False, "error": "not aligned"}
        return [flight(0.05) if x < 0.5 else refused for x in levels]

    summary, plan = run_sweep(1, FlightSpec(), steps=1, jobs=2, evaluate=evaluate)
    assert summary["max_level"] < 0.5 <= summary["first_fail_level"]
    assert summary["tracking_position_rmse_m_at_thesis_max"] is None and not summary["passed_at_thesis_max"]
    assert "not aligned" in sweep_table(summary, plan)


@pytest.mark.slow
def test_scenario_1_at_the_thesis_maximum_stays_below_the_limit(settings):
    """Race 3 on the EKF with 0.4 s delay, 57.3 °/s gyro and 20° attitude noise (Table 27;
    the thesis tracked 0.42 m there): the estimator aligns in the hover, the FC's filtered
    rate loop keeps it calm, the MPC's line search rides out the noisy estimate."""
    result = fly_case(FlightSpec(), make_plan(1, settings).overrides(1.0, settings))
    assert result["error"] is None and passed(result)
