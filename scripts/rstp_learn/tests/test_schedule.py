"""Cosine schedule, DDIM step indices and coefficients."""
import math

import numpy as np

from rstp_learn.schedule import Schedule, cosine_schedule, ddim_timesteps


def test_cosine_schedule_and_ddim_indices():
    betas, ab = cosine_schedule(100)
    assert betas.shape == ab.shape == (100,)
    assert np.all(betas > 0) and np.all(betas <= 0.999)
    assert np.all(np.diff(ab) < 0) and 0 < ab[-1] < ab[0] < 1
    f = lambda i: math.cos((i / 100 + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    assert abs(ab[0] - f(1) / f(0)) < 1e-15
    assert abs(ab[49] - f(50) / f(0)) < 1e-12
    assert ddim_timesteps(100, 8) == [84, 72, 60, 48, 36, 24, 12, 0]
    assert ddim_timesteps(100, 1) == [0]
    assert ddim_timesteps(100, 100) == list(range(99, -1, -1))
    co = Schedule(100).ddim_coefficients(8)
    assert [c.t for c in co] == [84, 72, 60, 48, 36, 24, 12, 0]
    assert co[-1].abar_prev == 1.0 and co[-1].c6 == 0.0
    assert all(c.t_prev == n.t for c, n in zip(co, co[1:]))
