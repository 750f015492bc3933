"""Ball flight: exact contacts, bounce response, consistency on both sides of a bounce."""

import numpy as np
import pytest

from hw_mocks.physics import G_MM_S2, BallParams, Flight, bounce_response

DRAG = BallParams(diameter_mm=67.0, restitution=0.75, friction=0.5, drag_k=2e-5)


def _shots(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        speed = rng.uniform(20_000, 30_000)
        heading = rng.uniform(0, 2 * np.pi)
        descent = np.radians(rng.uniform(5, 25))
        v = speed * np.array([np.cos(descent) * np.cos(heading), np.cos(descent) * np.sin(heading), -np.sin(descent)])
        yield (rng.uniform(500, 9000), rng.uniform(-200, 200)), rng.uniform(0.5, 2.0), v


@pytest.mark.parametrize("params", [BallParams(), DRAG], ids=["no_drag", "drag"])
def test_through_bounce_lands_exactly_where_asked(params):
    for xy, tc, v in _shots(5, 1):
        f = Flight.through_bounce(xy, tc, v, params, tc - 0.5, tc + 0.5)
        b = f.bounces[0]
        assert b.t_s == tc and (b.x_mm, b.y_mm) == xy
        p = f.position(tc)
        np.testing.assert_allclose(p, [xy[0], xy[1], params.radius_mm], atol=1e-6)
        np.testing.assert_allclose(f.velocity(tc - 1e-12), v, rtol=1e-6)


@pytest.mark.parametrize("params", [BallParams(), DRAG], ids=["no_drag", "drag"])
def test_trajectory_consistent_on_both_sides_of_contact(params):
    r = params.radius_mm
    for xy, tc, v in _shots(4, 2):
        f = Flight.through_bounce(xy, tc, v, params, tc - 0.4, tc + 0.4)
        b = f.bounces[0]
        eps = 1e-4
        before, after = f.position(tc - eps), f.position(tc + eps)
        # continuity: both sides meet at the contact, moving with v_in before and v_out after
        np.testing.assert_allclose(before, [*xy, r] - b.v_in * eps, atol=0.05)
        np.testing.assert_allclose(after, [*xy, r] + b.v_out * eps, atol=0.05)
        assert before[2] > r and after[2] > r
        np.testing.assert_allclose(b.v_out, bounce_response(b.v_in, params))
        # the ball never goes through the court
        t = np.linspace(f.t_start_s, f.t_end_s, 4001)
        assert np.nanmin(f.position(t)[:, 2]) >= r - 1e-6


def test_no_drag_contact_is_the_analytic_root():
    p0, v0 = np.array([0.0, 0.0, 1200.0]), np.array([15_000.0, 500.0, 2500.0])
    prm = BallParams()
    f = Flight.from_launch(p0, v0, 0.3, prm, 3.0)
    r = prm.radius_mm
    # z0 + vz t - g t^2 / 2 = r
    t_root = (v0[2] + np.sqrt(v0[2] ** 2 + 2 * G_MM_S2 * (p0[2] - r))) / G_MM_S2
    b = f.bounces[0]
    assert abs(b.t_s - (0.3 + t_root)) < 1e-12
    np.testing.assert_allclose([b.x_mm, b.y_mm], p0[:2] + v0[:2] * t_root, atol=1e-9)
    # restitution on the vertical component, friction only slows the tangential one
    assert b.v_out[2] == pytest.approx(-prm.restitution * b.v_in[2])
    assert np.hypot(*b.v_out[:2]) < np.hypot(*b.v_in[:2])
    # successive bounces get lower
    gaps = np.diff([x.t_s for x in f.bounces])
    assert len(f.bounces) >= 3 and np.all(np.diff(gaps) < 0)


def test_drag_contact_within_a_microsecond():
    f = Flight.from_launch((0, 0, 1500), (25_000, 0, 3000), 0.0, DRAG, 2.0)
    r = DRAG.radius_mm
    nodrag = Flight.from_launch((0, 0, 1500), (25_000, 0, 3000), 0.0, BallParams(67.0, 0.75, 0.5), 2.0)
    for b in f.bounces[:3]:
        z_lo, z_hi = f.position(b.t_s - 1e-6)[2], f.position(b.t_s)[2]
        assert z_lo > r - 1e-9 and abs(z_hi - r) < 1e-3
    # the contact is a real root: the ball is above the court just before
    assert f.position(f.bounces[0].t_s - 1e-6)[2] - r > 0
    # drag shortens the flight
    assert f.bounces[0].x_mm < nodrag.bounces[0].x_mm


def test_position_is_vectorised_and_nan_outside():
    f = Flight.through_bounce((1000, 0), 1.0, (20000, 0, -3000), BallParams(), 0.6, 1.5)
    t = np.array([[0.5, 0.7], [1.2, 1.6]])
    p = f.position(t)
    assert p.shape == (2, 2, 3)
    assert np.isnan(p[0, 0]).all() and np.isnan(p[1, 1]).all()
    assert np.isfinite(p[0, 1]).all() and np.isfinite(p[1, 0]).all()


def test_rejects_upward_contact_velocity():
    with pytest.raises(Exception):
        Flight.through_bounce((0, 0), 1.0, (1000, 0, 100), BallParams())


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    x=st.floats(0, 9000), y=st.floats(-200, 200), tc=st.floats(0.2, 5.0),
    vx=st.floats(-30_000, 30_000), vy=st.floats(-5_000, 5_000), vz=st.floats(-8_000, -300),
    e=st.floats(0.3, 0.95), mu=st.floats(0.0, 0.8),
)
def test_through_bounce_property(x, y, tc, vx, vy, vz, e, mu):
    prm = BallParams(restitution=e, friction=mu)
    f = Flight.through_bounce((x, y), tc, (vx, vy, vz), prm, tc - 0.3, tc + 0.5)
    b = f.bounces[0]
    assert (b.t_s, b.x_mm, b.y_mm) == (tc, x, y)
    t = np.linspace(f.t_start_s, f.t_end_s, 801)
    z = f.position(t)[:, 2]
    assert np.nanmin(z) >= prm.radius_mm - 1e-6
    # every later bounce is a real contact at z = radius, in time order
    ts = [bb.t_s for bb in f.bounces]
    assert ts == sorted(ts)
    for bb in f.bounces:
        assert abs(f.position(bb.t_s)[2] - prm.radius_mm) < 1e-6
