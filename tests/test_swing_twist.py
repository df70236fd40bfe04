"""Swing-twist decomposition (hypothesis properties) and clamp_angle."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import quat_close_up_to_sign, random_quats, singular_quats
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxlimits as jl

AXES = ["x", "y", "z", np.array([0.6, 0.0, 0.8]), np.array([1.0, 2.0, -2.0]) / 3.0]


def _axis_vec(a):
    return np.eye(3)["xyz".index(a)] if isinstance(a, str) else np.asarray(a)


finite = st.floats(-1, 1, allow_nan=False, allow_subnormal=False)
quat_st = st.tuples(finite, finite, finite, finite).filter(lambda t: sum(x * x for x in t) > 1e-6)


def _unit(t):
    q = np.array(t, np.float64)
    return q / np.linalg.norm(q)


def _special_for_axis(a):
    """Quaternions on the swing singularity for axis a (w = v·a = 0), the identity, π twists."""
    a = _axis_vec(a)
    perp = np.cross(a, [0.3, 0.5, 0.7])
    perp /= np.linalg.norm(perp)
    other = np.cross(a, perp)
    qs = [[1.0, 0, 0, 0], [0.0, *perp], [0.0, *other], [0.0, *(0.6 * perp + 0.8 * other)], [0.0, *a],
          [np.cos(0.3), *(np.sin(0.3) * a)], [1e-9, *(np.sqrt(1 - 1e-18) * perp)]]
    return np.array(qs)


def _check(q, a, dtype, atol):
    a_vec = _axis_vec(a)
    qj = jnp.asarray(q, dtype)
    swing, twist = jl.swing_twist(qj, a)
    tw2, sw2 = jl.twist_swing(qj, a)
    np.testing.assert_allclose(np.asarray(jl.quat_mul(swing, twist)), q, atol=atol)
    np.testing.assert_allclose(np.asarray(jl.quat_mul(tw2, sw2)), q, atol=atol)
    np.testing.assert_array_equal(np.asarray(tw2), np.asarray(twist))
    for s in (swing, sw2):
        s = np.asarray(s, np.float64)
        assert np.abs(s[..., 1:] @ a_vec).max() <= atol  # swing axis ⟂ twist axis
        np.testing.assert_allclose(np.linalg.norm(s, axis=-1), 1, atol=atol)
    t = np.asarray(twist, np.float64)
    # twist is a rotation about a: its vector part is parallel to a
    assert np.abs(np.cross(t[..., 1:], a_vec)).max() <= atol
    np.testing.assert_allclose(np.linalg.norm(t, axis=-1), 1, atol=atol)
    # q and -q: the same rotations back
    s_n, t_n = jl.swing_twist(-qj, a)
    assert quat_close_up_to_sign(jl.quat_mul(s_n, t_n), q).max() <= atol
    assert quat_close_up_to_sign(s_n, swing).max() <= atol
    assert quat_close_up_to_sign(t_n, twist).max() <= atol


@pytest.mark.parametrize("a", AXES, ids=["x", "y", "z", "v1", "v2"])
@settings(max_examples=150, deadline=None)
@given(t=quat_st)
def test_swing_twist_properties_hypothesis(a, t):
    _check(_unit(t)[None], a, np.float64, 1e-12)


@pytest.mark.parametrize("a", AXES, ids=["x", "y", "z", "v1", "v2"])
def test_swing_twist_bulk_and_singular(a, dtype):
    q = np.concatenate([random_quats(20000, seed=8), singular_quats(), _special_for_axis(a),
                        -_special_for_axis(a)])
    atol = 4e-6 if dtype == np.float32 else 1e-12
    _check(q, a, dtype, atol)
    swing, twist = jl.swing_twist(jnp.asarray(_special_for_axis(a)[1:4], dtype), a)
    # at the singularity: twist = identity, swing = q
    np.testing.assert_array_equal(np.asarray(twist), np.tile([1.0, 0, 0, 0], (3, 1)))


@pytest.mark.parametrize("a", AXES, ids=["x", "y", "z", "v1", "v2"])
def test_swing_twist_gradients_finite(a, dtype):
    def f(q):
        s, t = jl.swing_twist(q, a)
        t2, s2 = jl.twist_swing(q, a)
        w = jnp.arange(1.0, 5.0, dtype=q.dtype)
        return jnp.sum((s + 2 * t + 3 * s2 + 4 * t2) * w)

    g = jax.jit(jax.grad(f))
    for q in np.concatenate([_special_for_axis(a), -_special_for_axis(a), singular_quats()[:50]]):
        assert np.all(np.isfinite(np.asarray(g(jnp.asarray(q, dtype)))))


def test_bad_axis():
    with pytest.raises(ValueError, match="twist_axis"):
        jl.swing_twist(jnp.array([1.0, 0, 0, 0]), "w")
    with pytest.raises(ValueError, match=r"\(3,\)"):
        jl.swing_twist(jnp.array([1.0, 0, 0, 0]), jnp.ones(2))


def _ref_clamp(theta, lo, hi):
    """Brute force: the closest point of a dense sampling of the arc, by angle on the circle."""
    d = np.mod(theta - lo, 2 * np.pi)
    if d <= hi - lo:
        return lo + d
    du, dl = d - (hi - lo), 2 * np.pi - d
    return hi if du < dl else lo


@settings(max_examples=300, deadline=None)
@given(theta=st.floats(-20, 20, allow_subnormal=False), lo=st.floats(-np.pi, np.pi, allow_subnormal=False),
       width=st.floats(0, 2 * np.pi, allow_subnormal=False))
def test_clamp_angle_hypothesis(theta, lo, width):
    hi = lo + width
    out = float(jl.clamp_angle(theta, lo, hi))
    assert lo <= out <= hi
    ref = _ref_clamp(theta, lo, hi)
    # same point on the circle as the reference
    assert abs(np.angle(np.exp(1j * (out - ref)))) <= 1e-9
    # nearest by angle: no admissible angle is closer
    grid = np.linspace(lo, hi, 2001)
    dist = lambda x: np.abs(np.angle(np.exp(1j * (x - theta))))  # noqa: E731
    assert dist(out) <= dist(grid).min() + 1e-9
    if lo <= theta <= hi:
        assert out == theta


def test_clamp_angle_nearest_by_angle_not_sin():
    # [-10°, 170°]: 200° (= -160°) is 30° from 170° and 150° from -10°; goes to 170°.
    lo, hi = np.deg2rad(-10.0), np.deg2rad(170.0)
    assert np.isclose(float(jl.clamp_angle(np.deg2rad(-160.0), lo, hi)), hi)
    assert np.isclose(float(jl.clamp_angle(np.deg2rad(-20.0), lo, hi)), lo)
    g = jax.jit(jax.grad(lambda t: jl.clamp_angle(t, lo, hi)))
    assert float(g(0.3)) == 1.0 and float(g(-1.0)) == 0.0
    out = jl.clamp_angle(jnp.linspace(-7, 7, 30, dtype=jnp.float32), jnp.float32(-1), jnp.float32(2))
    assert out.dtype == jnp.float32 and np.all((out >= -1) & (out <= 2))


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_clamp_half_angle_matches_clamp_angle(dtype):
    """The half-angle clamp (no atan2 / mod per rotation) against the angle reference, on random
    arcs and the special values: θ = ±π, ±π/2, 0, at the ends, arcs touching ±π, empty arcs."""
    rng = np.random.default_rng(3)
    n = 20000
    th = rng.uniform(-np.pi, np.pi, n)
    lo, hi = np.sort(rng.uniform(-np.pi, np.pi, (2, n)), axis=0)
    th[:5] = [-np.pi, np.pi, 0.0, np.pi / 2, -np.pi / 2]
    lo[5:200:3], hi[6:200:3] = -np.pi, np.pi
    th[200:300], th[300:400] = lo[200:300], hi[300:400]
    hi[400:500] = lo[400:500]
    th, lo, hi = (np.asarray(np.asarray(a, dtype), np.float64) for a in (th, lo, hi))
    ref = np.array([_ref_clamp(*a) for a in zip(th, lo, hi)])
    d = np.mod(th - lo, 2 * np.pi)
    tie = np.abs((d - (hi - lo)) - (2 * np.pi - d)) < 1e-5  # equidistant ends: either is right
    c, s = jax.jit(jl.clamp_half_angle)(*(jnp.asarray(a, dtype) for a in (np.cos(th / 2), np.sin(th / 2), lo, hi)))
    c, s = np.asarray(c, np.float64), np.asarray(s, np.float64)
    # the same rotation: (c, s) or (−c, −s) (θ = π vs −π)
    err = np.minimum(np.hypot(c - np.cos(ref / 2), s - np.sin(ref / 2)),
                     np.hypot(c + np.cos(ref / 2), s + np.sin(ref / 2)))
    tol = 1e-12 if dtype == jnp.float64 else 1e-6
    assert err[~tie].max() <= tol, err[~tie].max()
    assert tie.sum() < 5 and np.all(c >= -tol)
    inside = (th >= lo + 1e-5) & (th <= hi - 1e-5)  # (at the ends: either side's rounding)
    assert np.array_equal(c[inside], np.asarray(np.cos(th / 2), dtype)[inside])
    assert np.array_equal(s[inside], np.asarray(np.sin(th / 2), dtype)[inside])


def test_clamp_half_angle_gradients():
    """Inside: identity in (c, s), nothing w.r.t. the limits; outside: the limit's (cos, sin)."""
    lo, hi = -0.4, 1.1
    f = jax.jit(jax.jacrev(lambda c, s, a, b: jnp.stack(jl.clamp_half_angle(c, s, a, b)), argnums=(0, 1, 2, 3)))
    for th, (dc, ds, dlo, dhi) in [
        (0.3, ([1, 0], [0, 1], [0, 0], [0, 0])),
        (2.0, ([0, 0], [0, 0], [0, 0], [-np.sin(hi / 2) / 2, np.cos(hi / 2) / 2])),
        (-1.5, ([0, 0], [0, 0], [-np.sin(lo / 2) / 2, np.cos(lo / 2) / 2], [0, 0])),
    ]:
        jac = f(np.cos(th / 2), np.sin(th / 2), lo, hi)
        for got, want in zip(jac, (dc, ds, dlo, dhi)):
            np.testing.assert_allclose(np.asarray(got), want, atol=1e-15)
