"""What `companion bench` times for the estimator, and the replay work a delayed fix costs,
counted in filter nodes (independent of the machine's load; the times are not asserted)."""
from __future__ import annotations

import pytest

from estimator import EstimatorConfig, benchmark


@pytest.mark.parametrize("filter_rate", [0.0, 100.0])
def test_bench_times_delayed_fixes_with_velocity_replayed_once(filter_rate):
    r = benchmark(seconds=6.0, delay=0.4, config=EstimatorConfig(filter_rate_hz=filter_rate))
    assert {"ekf_realtime_factor", "ekf_us_per_imu", "ekf_us_per_delayed_update"} <= set(r)
    assert r["ekf_delayed_fixes"] >= 25
    # The fixes are timed with their velocity, fused at the fix's past node with its
    # position (all but those of the first 1.5 s, below the 1 m/s the velocity needs).
    assert r["ekf_velocity_updates"] >= r["ekf_delayed_fixes"] - 8
    # One replay per fix over its 0.4 s: the nodes of 0.4 s (400 Hz samples, or 100 Hz
    # periodic nodes plus those the 25 Hz attitude and the magnetometer add), not twice that.
    nodes = 0.4 * (filter_rate or 400.0)
    assert 0.9 * nodes <= r["ekf_replayed_nodes_per_fix"] <= 1.4 * nodes
