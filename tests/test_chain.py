"""The flight as one reference (climb, settle, lap) and the per-tick position table."""
import numpy as np
import pytest

from companion.experiments import load_trajectory
from offboard import PositionTable, climb_settle_fly, plan_min_snap, TimeAllocation


@pytest.fixture(scope="module")
def lap():
    return load_trajectory("race", 1)


def test_chain_is_each_part_on_its_own_clock_and_continuous(lap):
    start = lap.sample(0.0)
    ground = start.p[0] * [1, 1, 0]
    climb = plan_min_snap(np.array([ground, start.p[0]]), TimeAllocation(v_max=1.0, a_max=1.5), yaw=float(start.yaw[0]))
    chain = climb_settle_fly(climb, 2.0, lap)
    assert chain.duration == pytest.approx(climb.duration + 2.0 + lap.duration)
    t_lap = chain.start_of(2)
    ts = np.linspace(0.0, lap.duration, 200)
    np.testing.assert_allclose(chain.flat(t_lap + ts).p, lap.flat(ts).p, atol=1e-9)
    np.testing.assert_allclose(chain.flat(np.array([0.0])).p[0], ground, atol=1e-9)
    # Settling holds the lap's start, at rest, with its heading.
    settle = chain.flat(np.linspace(climb.duration, t_lap, 20))
    np.testing.assert_allclose(settle.p, np.tile(start.p[0], (20, 1)), atol=1e-9)
    np.testing.assert_allclose(settle.v, 0.0, atol=1e-9)
    # No jump anywhere: position continuous across both joints at 1 ms.
    dense = chain.flat(np.arange(0.0, chain.duration, 0.001)).p
    assert np.max(np.linalg.norm(np.diff(dense, axis=0), axis=1)) < 0.03  # < 30 m/s × 1 ms


def test_position_table_matches_the_trajectory(lap):
    table = PositionTable(lap)
    ts = np.random.default_rng(0).uniform(0.0, lap.duration, 300)
    err = np.array([table(t) for t in ts]) - lap.flat(ts).p
    assert np.abs(err).max() < 1e-3
    np.testing.assert_allclose(table(-5.0), lap.flat(np.array([0.0])).p[0])
    np.testing.assert_allclose(table(lap.duration + 5.0), lap.flat(np.array([lap.duration])).p[0])
