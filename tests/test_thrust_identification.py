"""Thrust model identification: the simulated flight, the lag-aware fit, the CLI and its TOML."""
import json

import numpy as np
import pytest

from companion.cli import main
from companion.experiments import load_settings
from offboard import ThrustModel, VehicleParams
from offboard.thrust_model import identify_thrust, motor_lag
from sitl import FcConfig, SimConfig, SimVehicle, thrust_identification_flight

MASS = VehicleParams().mass
TAU = VehicleParams().motor_time_constant


def _world(curve: float, rotor_thrust_max: float) -> SimConfig:
    return SimConfig(vehicle=VehicleParams(rotor_thrust_max=rotor_thrust_max), fc=FcConfig(thrust_curve=curve))


def _identify(sim: SimConfig, seed: int = 0):
    u, specific_force_z = thrust_identification_flight(sim, seed, prior=ThrustModel(), mass=MASS)
    return identify_thrust(u, MASS * specific_force_z, dt=1.0 / sim.imu.rate_hz, motor_time_constant=TAU)


def test_motor_lag_is_the_exact_first_order_step_response():
    dt = 0.0025
    y = motor_lag(np.r_[0.0, np.ones(40)], dt, TAU)
    np.testing.assert_allclose(y, 1.0 - np.exp(-np.arange(41) * dt / TAU), atol=1e-12)


@pytest.mark.parametrize("curve, rotor_thrust_max", [(0.0, 8.5), (0.3, 8.5), (0.0, 8.075), (0.3, 8.075)])
def test_flight_recovers_the_true_motor_curve(curve, rotor_thrust_max):
    sim = _world(curve, rotor_thrust_max)
    fit = _identify(sim, seed=1)
    true = ThrustModel(thrust_max=4.0 * rotor_thrust_max, curve=curve)
    assert fit.model.thrust_max == pytest.approx(true.thrust_max, rel=0.01)
    assert fit.model.curve == pytest.approx(curve, abs=0.015)
    assert fit.model.hover_throttle(MASS * sim.vehicle.gravity) == pytest.approx(
        true.hover_throttle(MASS * sim.vehicle.gravity), abs=0.002)
    # The flight reaches 3 g, so the race's upper thrust range is measured, not extrapolated far.
    assert fit.u_max > 0.8 and fit.residual_rms_n < 0.15


def _altitude_drift(sim: SimConfig, model: ThrustModel, seconds: float = 2.0) -> float:
    """Altitude change (m) holding zero rates on the model's hover throttle, open loop."""
    vehicle = SimVehicle(sim, position=(0.0, 0.0, 30.0), hovering=True)
    u = model.hover_throttle(MASS * sim.vehicle.gravity)
    for k in range(1, int(seconds * 100) + 1):
        vehicle.set_setpoint(np.zeros(3), u)
        vehicle.advance(k * 0.01)
    return float(vehicle.truth().p[2] - 30.0)


def test_identified_hover_throttle_holds_altitude_where_the_default_model_sinks():
    sim = _world(0.3, 8.075)
    assert _altitude_drift(sim, ThrustModel()) < -3.0
    assert abs(_altitude_drift(sim, _identify(sim).model)) < 0.1


def test_cli_writes_a_thrust_table_the_config_loads(tmp_path, capsys):
    out = tmp_path / "thrust.toml"
    args = ["identify-thrust", "--simulate", "--noise", "fc.thrust_curve=0.3", "--world", "rotor_thrust_max=8.075"]
    assert main([*args, "--json", "--out", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["sim_thrust_max"] == pytest.approx(32.3) and result["sim_thrust_curve"] == pytest.approx(0.3)
    assert result["thrust_hover_throttle"] == pytest.approx(result["sim_hover_throttle"], abs=0.002)
    thrust = load_settings([out]).thrust
    assert thrust.thrust_max == pytest.approx(result["thrust_max"], rel=1e-5)
    assert thrust.curve == pytest.approx(result["thrust_curve"], rel=1e-5)


def test_cli_without_input_is_refused(capsys):
    assert main(["identify-thrust"]) == 2
    assert "--simulate" in capsys.readouterr().err
