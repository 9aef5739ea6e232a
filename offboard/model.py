"""The quadrotor as controllers and the simulator both see it: parameters and rotor layout.

Body FLU; rotors in an X configuration numbered like PX4's quad-X:
1 front-right, 2 rear-left, 3 front-left, 4 rear-right. Rotors 1 and 2 spin counter-
clockwise seen from above, 3 and 4 clockwise.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimator import GRAVITY



@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters (SI). Defaults: DESIGN.md / thesis vehicle."""

    mass: float = field(default=0.85, metadata={"range": (0.05, 50.0), "unit": "kg"})
    inertia: tuple[float, float, float] = field(
        default=(0.001, 0.001, 0.0017), metadata={"range": (1e-6, 10.0), "unit": "kg m^2"}
    )
    arm_length: float = field(default=0.15, metadata={"range": (0.02, 2.0), "unit": "m"})
    # Rotor yaw reaction torque per newton of rotor thrust.
    torque_coeff: float = field(default=0.05, metadata={"range": (0.0, 1.0), "unit": "m"})
    rotor_thrust_max: float = field(default=8.5, metadata={"range": (0.1, 200.0), "unit": "N"})
    rotor_thrust_min: float = field(default=0.0, metadata={"range": (0.0, 200.0), "unit": "N"})
    motor_time_constant: float = field(default=0.03, metadata={"range": (0.0, 1.0), "unit": "s"})
    # Rotor drag (Faessler et al. 2018): a_drag = -R diag(d) R^T v, per unit mass.
    rotor_drag: tuple[float, float, float] = field(
        default=(0.35, 0.35, 0.10), metadata={"range": (0.0, 5.0), "unit": "1/s"}
    )
    body_rate_max: tuple[float, float, float] = field(
        default=(np.radians(1500.0), np.radians(1500.0), np.radians(900.0)),
        metadata={"range": (0.1, 100.0), "unit": "rad/s"},
    )
    gravity: float = field(default=GRAVITY, metadata={"range": (0.0, 30.0), "unit": "m/s^2"})

    @property
    def inertia_matrix(self) -> np.ndarray:
        return np.diag(self.inertia)

    @property
    def thrust_max(self) -> float:
        """Maximum collective thrust (N)."""
        return 4.0 * self.rotor_thrust_max

    @property
    def thrust_min(self) -> float:
        return 4.0 * self.rotor_thrust_min

    @property
    def hover_thrust(self) -> float:
        """Collective thrust (N) that balances gravity."""
        return self.mass * self.gravity


def rotor_positions(params: VehicleParams) -> np.ndarray:
    """Rotor hub positions in body FLU (m), (4, 3), PX4 quad-X order."""
    a = params.arm_length / np.sqrt(2.0)
    return np.array([[a, -a, 0.0], [-a, a, 0.0], [a, a, 0.0], [-a, -a, 0.0]])


def rotor_directions(params: VehicleParams) -> np.ndarray:
    """Sign of each rotor's drag torque about body +z (FLU), (4,).

    A rotor spinning counter-clockwise seen from above drags the body clockwise, i.e. -z.
    The world and the FC mixer both use this one table.
    """
    return np.array([-1.0, -1.0, 1.0, 1.0])


def allocation_matrix(params: VehicleParams) -> np.ndarray:
    """Map rotor thrusts f (4,) N to ``[collective thrust N, torque_x, torque_y, torque_z]`` N m.

    Torque from thrust at hub r along body +z: r x [0, 0, f] = [r_y f, -r_x f, 0].
    """
    r = rotor_positions(params)
    return np.vstack(
        [
            np.ones(4),
            r[:, 1],
            -r[:, 0],
            params.torque_coeff * rotor_directions(params),
        ]
    )
