"""The momentum observer (coopload/streaming/observer.py) against the residual written out term by term
(tests/reference.py: observer_reference), including the sub-steps after a gap longer than 1/K_I.

Gaps with K_I h != 1: at K_I h = 1 exactly the factor (1 - K_I h)^(n - 1) is 0 and the first
sub-step's term drops out, so such a gap cannot tell a wrong exponent or a wrong first step."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from coopload.streaming.observer import MomentumObserver
from coopload.robots.kinematics import base_model

from .reference import observer_reference


def _samples(model, gaps, seed):
    rng = np.random.default_rng(seed)
    q0 = pin.neutral(model) + 0.4
    out = []
    for k, dt in enumerate([None, *gaps]):
        q = q0 + 0.05 * rng.standard_normal(model.nv)
        out.append((q, 0.3 * rng.standard_normal(model.nv), 5.0 * rng.standard_normal(model.nv),
                    rng.standard_normal(model.nv), dt))
    return out


GAPS = {  # K_I = 50 unless a gain vector is given: 1 / K_I = 20 ms
    "short_ticks": ([0.005, 0.001, 0.0125, 0.02], 50.0),
    "long_gaps": ([0.09, 0.005, 0.033, 0.25, 0.0211], 50.0),
    "per_joint_gain": ([0.09, 0.004, 0.061, 0.005], np.array([50.0, 20.0, 35.0, 50.0, 10.0, 42.0, 5.0])),
}


@pytest.mark.parametrize("case", list(GAPS))
def test_the_observer_matches_the_residual_written_out(case):
    gaps, gain = GAPS[case]
    model = pin.Model(base_model("iiwa14"))
    samples = _samples(model, gaps, seed=len(case))
    ref = observer_reference(model, samples, gain)
    obs = MomentumObserver(model, gain)
    checked = 0
    for (q, dq, tau, known, dt), r_ref in zip(samples, ref):
        r = obs.update(q, dq, tau, known, dt=dt)
        np.testing.assert_allclose(r, r_ref, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(r_ref).max()))
        checked += 1
    assert checked == len(gaps) + 1 and np.abs(ref[-1]).max() > 0.1  # the residuals are not trivially 0


def test_a_long_gap_is_the_same_as_its_sub_steps_with_the_sample_held():
    """0.09 s at K_I = 50: five sub-steps of 18 ms (K_I h = 0.9), as five ticks of 18 ms with the newest
    sample held, fed to a second observer."""
    model = pin.Model(base_model("iiwa14"))
    rng = np.random.default_rng(5)
    one, five = MomentumObserver(model, 50.0), MomentumObserver(model, 50.0)
    q0 = pin.neutral(model) + 0.4
    checked = 0
    for k in range(5):
        q, dq, tau = q0 + 0.01 * rng.standard_normal(7), 0.1 * rng.standard_normal(7), rng.standard_normal(7)
        r1 = one.update(q, dq, tau, dt=None if k == 0 else 0.09)
        for _ in range(1 if k == 0 else 5):
            r5 = five.update(q, dq, tau, dt=None if k == 0 else 0.018)
        np.testing.assert_allclose(r1, r5, rtol=1e-10, atol=1e-10)
        checked += 1
    assert checked == 5 and np.abs(r1).max() > 0.1


def test_the_default_gain_is_50_per_second_and_integer_input_is_taken_as_float():
    """K_I = 50 1/s unless given (the 20 ms time constant the docs and the session spec promise), and
    JSON-style integer lists give the same r as floats."""
    model = pin.Model(base_model("iiwa14"))
    samples = _samples(model, [0.004, 0.03], seed=9)
    ref = observer_reference(model, samples, 50.0)
    obs = MomentumObserver(model)
    for (q, dq, tau, known, dt), r_ref in zip(samples, ref):
        np.testing.assert_allclose(obs.update(q, dq, tau, known, dt=dt), r_ref, rtol=1e-9, atol=1e-9)
    ints = MomentumObserver(model, 50)
    q, dq = [0, 1, 0, -1, 0, 1, 0], [0, 0, 1, 0, 0, 0, 0]
    floats = MomentumObserver(model, 50.0)
    for dt in (None, 0.005, 0.05):
        np.testing.assert_array_equal(ints.update(q, dq, [1] * 7, dt=dt),
                                      floats.update(np.array(q, float), np.array(dq, float), np.ones(7), dt=dt))
