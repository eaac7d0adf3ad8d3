"""evaluate_cost's hand-written sums repeat numpy's reductions bit for bit."""

from __future__ import annotations

import numpy as np

from riskmap.cost import default_params, evaluate_cost
from riskmap.measurements import Measurements


def test_point_risk_is_the_channel_sum_bit_for_bit() -> None:
    rng = np.random.default_rng(19)
    for S in (1, 3, 16, 211, 405, 900):
        shape = (S, 30)
        m = Measurements(
            d_ref=rng.uniform(0.0, 20.0, shape),
            d_sdf=rng.uniform(-1.0, 3.0, shape),
            d_tl=rng.choice([100.0, 5.0, -2.0], shape) * rng.uniform(0.5, 1.0, shape),
            p_col=rng.uniform(0.0, 1.0, shape) ** 8,
            accel=rng.normal(0.0, 2.0, shape),
            yaw_rate=rng.normal(0.0, 0.3, shape),
            speed=rng.uniform(0.0, 15.0, shape),
            crosses_red=np.zeros(S, dtype=bool),
        )
        c = evaluate_cost(m, default_params(), np.full((S, 1), 13.9))
        np.testing.assert_array_equal(c.point_risk, c.channel_risk.sum(axis=-1))
        np.testing.assert_array_equal(c.risk, c.channel_risk.sum(axis=-1).mean(axis=1))
