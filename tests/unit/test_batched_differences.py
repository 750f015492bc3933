"""The sphere fits' batched Jacobian is scipy's own forward differences: the same fit, step for step."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from appliance.analysis.refine import BatchedDifferences


def _residuals(Q: np.ndarray, t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(m, 3) parameter sets → (m, P): a damped sine, nonlinear in all three."""
    a, w, c = Q[:, 0:1], Q[:, 1:2], Q[:, 2:3]
    return a * np.exp(-0.3 * t) * np.sin(w * t + c) - y


@settings(max_examples=40, deadline=None)
@given(a=st.floats(0.5, 3.0), w=st.floats(0.5, 2.5), c=st.floats(-1.0, 1.0),
       start=st.sampled_from(["zero", "upper", "lower", "inside"]), noise_seed=st.integers(0, 1000))
def test_the_batched_jacobian_takes_scipys_own_steps(a: float, w: float, c: float, start: str, noise_seed: int) -> None:
    t = np.linspace(0.0, 6.0, 40)
    y = _residuals(np.array([[a, w, c]]), t, np.zeros_like(t))[0]
    y = y + np.random.default_rng(noise_seed).normal(0.0, 0.05, t.size)
    lo, hi = [-4.0, 0.0, -2.0], [4.0, 3.0, 2.0]
    # starts at 0 (scipy's √eps step), on a bound (a step that must turn back) and inside
    x0 = {"zero": [0.0, 1.0, 0.0], "upper": [4.0, 3.0, 2.0], "lower": [-4.0, 0.0, -2.0], "inside": [1.0, 1.2, 0.3]}[start]
    x0 = np.clip(np.array(x0) + 0.0, lo, hi)
    many = lambda Q: _residuals(Q, t, y)  # noqa: E731
    ref = least_squares(lambda x: many(x[None])[0], x0, jac="2-point", diff_step=1e-3, bounds=(lo, hi), max_nfev=60)
    prob = BatchedDifferences(many, lo, hi, rel_step=1e-3)
    got = least_squares(prob.fun, x0, jac=prob.jac, bounds=(lo, hi), max_nfev=60)
    assert got.nfev == ref.nfev
    np.testing.assert_array_equal(got.x, ref.x)
    np.testing.assert_array_equal(got.jac, ref.jac)


def test_the_jacobian_is_right_where_scipy_did_not_just_evaluate() -> None:
    t = np.linspace(0.0, 6.0, 30)
    many = lambda Q: _residuals(Q, t, np.zeros_like(t))  # noqa: E731
    prob = BatchedDifferences(many, [-4.0, 0.0, -2.0], [4.0, 3.0, 2.0], rel_step=1e-3)
    x = np.array([1.0, 1.5, 0.2])
    prob.fun(np.array([2.0, 1.0, 0.0]))  # a residual cached elsewhere must not be used
    J = prob.jac(x)
    fresh = BatchedDifferences(many, [-4.0, 0.0, -2.0], [4.0, 3.0, 2.0], rel_step=1e-3)
    fresh.fun(x)  # as scipy does: the residual at x first, then the Jacobian there
    np.testing.assert_array_equal(J, fresh.jac(x))
    stale = many(np.array([[2.0, 1.0, 0.0]]))[0]
    assert not np.allclose(J[:, 0], (many((x + [1e-3, 0, 0])[None])[0] - stale) / 1e-3)
