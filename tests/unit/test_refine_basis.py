"""The sphere basis evaluated only where the swept ball can reach equals the full evaluation."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from appliance.analysis.refine import OutlineGeometry, _shading_terms, _sphere_basis_many, _sphere_samples


@settings(max_examples=60, deadline=None)
@given(r=st.floats(1.0, 12.0), bu=st.floats(-15.0, 15.0), bv=st.floats(-15.0, 15.0),
       du=st.floats(-3.0, 3.0), dv=st.floats(-3.0, 3.0), u_img=st.floats(0.0, 1280.0), v_img=st.floats(0.0, 720.0),
       with_light=st.booleans())
def test_masked_basis_equals_the_full_one(r, bu, bv, du, dv, u_img, v_img, with_light) -> None:
    geom = OutlineGeometry.at(u_img, v_img, 700.0, (640.0, 360.0))  # off-axis: elongated, shifted outline
    half = int(np.ceil(r * 1.3 * geom.sec**2 + 0.5 * max(abs(bu), abs(bv)) + 4 + 6))
    gy, gx = np.mgrid[-half : half + 1, -half : half + 1]
    xs, ys = gx.ravel().astype(float), gy.ravel().astype(float)
    light = np.array([0.3, -0.8, -0.5]) / np.linalg.norm([0.3, -0.8, -0.5]) if with_light else None
    full = _shading_terms(_sphere_samples(xs, ys, du, dv, r, bu, bv, 1.0, geom), 2, geom, light)
    fast = _sphere_basis_many(xs, ys, *(np.array([x]) for x in (du, dv, r, bu, bv)), 1.0, 2, geom, light)[0]
    assert full.shape == fast.shape
    np.testing.assert_allclose(fast, full, rtol=0, atol=1e-12)
    assert np.count_nonzero(full[0]) > 0
