"""Joint-limit types: properties (hypothesis), single-axis checks by hand, gradients, errors."""

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    PAD,
    all_seqs,
    eqns,
    fd_jacobian,
    forward,
    forward_and_grad,
    near_pi_quats,
    quat_close_up_to_sign,
    random_quats,
    scan_lengths,
    singular_quats,
    value_and_jacrev,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import jaxlimits as jl
from experiments.problems import KINDS, make_limit, project_bisection
from jaxlimits._projection import _FIRST

PI = np.pi


_CLAMP = jax.jit(lambda lim, x: lim.clamp(x))


def _rotations(limit, n, seed, dtype):
    """Uniform on SO(3), near identity, near the limit (clamped and perturbed), singular sets."""
    rng = np.random.default_rng(seed)
    u = random_quats(n, seed)
    near_id = np.concatenate([np.ones((n // 4, 1)), 1e-3 * rng.normal(size=(n // 4, 3))], 1)
    c = np.asarray(forward_and_grad(limit, np.asarray(u[: n // 2], dtype))[0], np.float64)
    near_lim = c + rng.normal(size=c.shape) * 10 ** rng.uniform(-8, -2, (len(c), 1))
    q = np.concatenate([u, near_id, near_lim, c, singular_quats()])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.asarray(q, dtype)


def _finite(grads) -> bool:
    g_lim, g_x = grads
    return all(np.all(np.isfinite(a)) for a in g_lim + [g_x])


def _tol(dtype):
    return 2e-5 if dtype == np.float32 else 1e-11


def _qvec_tol(kind, q, dtype):
    """Per-rotation tolerance: limits that rebuild w = sqrt(1 - |v|²) from a clamped quaternion
    vector (cylinder, ellipsoid, swing in qvec space) recover w only to ~eps/w, at most
    sqrt(eps), next to angle π (see qvec_to_quat); elsewhere the plain tolerance."""
    base = _tol(dtype)
    eps = np.finfo(dtype).eps
    w = np.abs(np.asarray(q, np.float64)[..., 0])
    if kind in ("hinge", "euler") or "mrp" in kind or "expmap" in kind:
        return np.full_like(w, base)
    return base + 4 * np.minimum(np.sqrt(8 * eps), 8 * eps / np.maximum(w, 1e-300))


def _check_properties(kind, limit, seed):
    """clamp / violation / contains properties, and finite gradients (w.r.t. the limit's numbers
    and q) at every rotation of the sample, at their clamps (inside or on the boundary: violation
    exactly zero must have a finite gradient) and at 20000 more uniform ones; float32 and float64.
    Every call is one compiled program (helpers.forward_and_grad) per limit structure and dtype."""
    many = random_quats(20_000, seed=1)
    for dtype in (np.float32, np.float64):
        q = _rotations(limit, 600, seed % 1000, dtype)
        c, v, _, *g = forward_and_grad(limit, q)
        tol = _qvec_tol(kind, c, dtype)
        assert np.all(np.isfinite(c))
        assert np.all(c[:, 0] >= 0)
        assert _finite(g)
        # contains(clamp(q)) (default atol), violation(clamp(q)) == 0 (to rounding)
        cc, vc, contained, *gc = forward_and_grad(limit, c)
        assert np.all(vc <= tol)
        assert bool(contained.all())
        assert _finite(gc)
        # idempotent; inside unchanged (up to sign)
        assert np.all(quat_close_up_to_sign(cc, c) <= tol)
        # q and -q give the same result
        assert np.all(quat_close_up_to_sign(forward_and_grad(limit, -q)[0], c) <= tol)
        inside = v <= _tol(dtype)
        assert np.all(quat_close_up_to_sign(c[inside], q[inside]) <= tol[inside])
        # violation > 0 wherever the clamp moved q
        moved = quat_close_up_to_sign(c, q) > 10 * tol
        assert np.all(v[moved] > 0)
        for i in range(0, len(many), PAD):
            assert _finite(forward_and_grad(limit, many[i:i + PAD].astype(dtype))[3:]), (kind, i)


@pytest.mark.parametrize("kind", [k for k in KINDS if "hull" not in k])
@settings(max_examples=2, deadline=None)
@given(seed=st.integers(0, 2**30))
def test_limit_properties(kind, seed):
    _check_properties(kind, make_limit(kind, np.random.default_rng(seed)), seed)


def test_hull_limit_properties():
    # GJK limits compile slowly: fixed seeds instead of hypothesis draws (one point: tests/test_gjk.py).
    # Seed 2 gives 3 points (a flat hull), seed 5 32 points. The flat one is padded with copies of
    # its first point (the same hull) to 32, so both share one compile per dtype.
    flat, full = (make_limit("hull", np.random.default_rng(s)) for s in (2, 5))
    assert flat.points.shape == (3, 3) and full.points.shape == (32, 3)
    padded = jl.ConvexHull(np.concatenate([flat.points, np.repeat(flat.points[:1], 29, 0)]))
    for lim, seed in ((padded, 2), (full, 5)):
        _check_properties("hull", lim, seed)


def test_swing_hull_limit_properties():
    _check_properties("swinghull", make_limit("swinghull", np.random.default_rng(5)), 5)


@pytest.mark.parametrize("kind", [k for k in KINDS if "hull" not in k])  # a polytope cannot hold the ball
def test_wide_limits_change_nothing(kind, dtype):
    wide = {
        "hinge": None,
        "euler": jl.EulerBox([-PI, -PI / 2, -PI], [PI, PI / 2, PI], "XYZ"),
        "cylinder": jl.EllipticCylinder((-PI, PI), (PI, PI)),
        "ellipsoid": jl.Ellipsoid((PI, PI, PI)),
    }
    if kind == "hinge":
        # a hinge removes the swing by design; the widest hinge keeps every pure twist
        lim = jl.Hinge(-PI, PI, "y")
        ang = np.linspace(-PI, PI, 101)
        q = np.stack([np.cos(ang / 2), 0 * ang, np.sin(ang / 2), 0 * ang], -1)
    else:
        if kind.startswith("swing"):
            _, space, order = kind.split("-")
            lim = jl.SwingTwist((-PI, PI), (PI, PI), space=space, order=order)
        else:
            lim = wide[kind]
        q = np.concatenate([random_quats(5000, seed=3), singular_quats(), near_pi_quats(500, 4)])
    tol = _tol(dtype)
    c = lim.clamp(jnp.asarray(q, dtype))
    err = quat_close_up_to_sign(c, q)
    if kind in ("euler",):
        err = err[np.abs(np.asarray(jl.quat_to_euler(jnp.asarray(q), "XYZ"))[:, 1]) < PI / 2 - 1e-3]
    # The clamp keeps q's own w (_qvec_w_moved), so the plain tolerance holds down to w =
    # 4·sqrt(eps) (before, with w rebuilt as sqrt(1 - |v|²), it took tol + 8·eps/w). Below it,
    # where the ball's boundary (radii at π) meets q, the projection's rounding of |v| = 1 moves
    # w by up to sqrt(eps) (see qvec_to_quat), and float32 also tries -v.
    eps = np.finfo(dtype).eps
    w = np.abs(np.asarray(q)[:, 0])
    bound = np.where(w >= 4 * np.sqrt(eps), tol, tol + np.sqrt(8 * eps))
    if kind != "euler":
        assert np.all(err <= bound[: len(err)])
    else:
        assert err.max() <= 1e3 * tol  # Euler round trip near (not at) the lock: eps / distance


def _about(axis, ang):
    e = np.eye(3)[axis]
    return np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * e])


@pytest.mark.parametrize("space", ["qvec", "expmap", "mrp"])
def test_single_axis_by_hand(space, dtype):
    # twist axis x; swing limits 40° about y and 70° about z; rotations about y and z
    a_y, a_z = np.deg2rad(40.0), np.deg2rad(70.0)
    limits = {
        "swing": jl.SwingTwist.from_degrees((-30, 30), (40, 70), space=space),
        "cyl": jl.EllipticCylinder.from_degrees((-30, 30), (40, 70)),
        "ellipsoid": jl.Ellipsoid.from_degrees((60, 40, 70)),
        "euler": jl.EulerBox.from_degrees([-60, -40, -70], [60, 40, 70], "XYZ"),
    }
    tol = 1e-5 if dtype == np.float32 else 1e-12
    qs, expect = [], []
    for axis, a in ((1, a_y), (2, a_z)):
        for frac in (0.3, 0.999, 1.0, 1.001, 1.5, 2.2):
            for sgn in (1, -1):
                ang = sgn * min(frac * a, PI)
                qs.append(_about(axis, ang))
                expect.append(_about(axis, sgn * min(abs(ang), a)))
    qs, expect = jnp.asarray(np.array(qs), dtype), np.array(expect)
    for name, lim in limits.items():
        c = np.asarray(forward(lim, qs)[0], np.float64)
        err = quat_close_up_to_sign(c, expect)
        assert err.max() <= tol, (name, err)
    # twist about x for the swing-twist types and the hinge
    degs = np.array([10.0, 30.0, 45.0, -100.0, 179.0])
    qt = jnp.asarray(np.array([_about(0, np.deg2rad(d)) for d in degs]), dtype)
    et = np.array([_about(0, np.deg2rad(np.clip(d, -30, 30) if abs(d) < 150 else 30.0)) for d in degs])
    for lim in (limits["swing"], jl.Hinge.from_degrees(-30, 30)):
        assert quat_close_up_to_sign(np.asarray(forward(lim, qt)[0], np.float64), et).max() <= tol


def test_twist_nearest_by_angle_not_sine():
    # twist range [-10°, 170°]; a twist of -160° is 30° from 170° but 150° from -10°
    lim = jl.SwingTwist.from_degrees((-10, 170), (30, 30))
    c = np.asarray(lim.clamp(jnp.asarray(_about(0, np.deg2rad(-160.0)))))
    assert quat_close_up_to_sign(c, _about(0, np.deg2rad(170.0))) <= 1e-12


def test_asymmetric_swing_quadrants():
    lim = jl.SwingTwist.from_degrees((-5, 5), ((20, 80), 50))  # about y: -20°..80°
    for deg, exp in ((60, 60), (100, 80), (-10, -10), (-40, -20)):
        c = np.asarray(lim.clamp(jnp.asarray(_about(1, np.deg2rad(deg)))))
        assert quat_close_up_to_sign(c, _about(1, np.deg2rad(exp))) <= 1e-12


@pytest.mark.parametrize("kind", ["swing-qvec-swing_twist", "swing-expmap-twist_swing", "swing-mrp-swing_twist",
                                  "cylinder", "ellipsoid", "hinge", "euler"])
def test_gradients_wrt_limit_parameters_match_fd(kind):
    rng = np.random.default_rng(7)
    limit = make_limit(kind, rng)
    q = jnp.asarray(random_quats(64, seed=8))
    # away from the boundary: rotations that are clearly outside (violation > 1e-3)
    q = q[np.asarray(limit.violation(q)) > 1e-3][:16]
    params, static = eqx.partition(limit, eqx.is_array)
    flat, unravel = jax.flatten_util.ravel_pytree(params)

    def f(x):
        lim = eqx.combine(unravel(jnp.asarray(x)), static)
        return jnp.concatenate([lim.clamp(q).ravel(), lim.violation(q)])

    both = value_and_jacrev(f)
    jr = np.asarray(both(flat)[1])
    fd = fd_jacobian(lambda x: both(jnp.asarray(x))[0], np.asarray(flat))
    np.testing.assert_allclose(jr, fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("kind", ["swing-qvec-swing_twist", "swing-mrp-twist_swing", "cylinder", "ellipsoid",
                                  "hinge", "euler"])
def test_gradients_wrt_unnormalized_q_match_fd(kind):
    # clamp normalizes and canonicalizes q first, with a hand-written tangent: check it against
    # central differences at non-unit q of both signs of w, and that zero / non-finite q (NaN
    # out) get a zero gradient, in both dtypes.
    limit = make_limit(kind, np.random.default_rng(11))
    rng = np.random.default_rng(12)
    q = random_quats(64, seed=13) * rng.uniform(0.3, 3.0, (64, 1)) * rng.choice([-1.0, 1.0], (64, 1))
    q = q[np.abs(q[:, 0]) > 0.05][:12]
    both = value_and_jacrev(lambda x: limit.clamp(x.reshape(-1, 4)).ravel())
    jr = np.asarray(both(jnp.asarray(q.ravel()))[1])
    fd = fd_jacobian(lambda x: both(jnp.asarray(x))[0], q.ravel())
    np.testing.assert_allclose(jr, fd, rtol=1e-5, atol=1e-6)
    for dt in (jnp.float32, jnp.float64):
        bad = jnp.array([[0.0, 0, 0, 0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 0], [1e30, 1, 0, 0]], dt)
        g = jax.jit(jax.grad(lambda x: jnp.sum(jnp.nan_to_num(limit.clamp(x)))))(bad)
        assert np.all(np.asarray(g[:3]) == 0)
        assert np.all(np.isfinite(np.asarray(g)))


def test_hinge_derivatives_forward_reverse_and_limits():
    # Hinge.clamp has a hand-written derivative in q (limits' through autodiff, joined only when
    # their tangent is not a symbolic zero): forward and reverse mode must agree with each other
    # and with central differences, for q and per-joint (broadcast) limits together, including
    # rotations on the 180° swing (w = x = 0), at twist ±π and inside / outside the interval.
    rng = np.random.default_rng(21)
    q = random_quats(24, seed=22).reshape(8, 3, 4) * rng.uniform(0.5, 2.0, (8, 3, 1))
    q[0, 0] = [0.0, 0.0, 0.6, 0.8]  # twist undefined
    q[0, 1] = [0.0, 1.0, 0.0, 0.0]  # twist π
    lo, hi = np.array([-1.0, -0.4, -3.0]), np.array([1.2, 0.3, 3.0])

    def f(x):
        qq, lo_, hi_ = x[:96].reshape(8, 3, 4), x[96:99], x[99:]
        return jl.Hinge(lo_, hi_, "x").clamp(qq).ravel()

    x = jnp.asarray(np.concatenate([q.ravel(), lo, hi]))
    jr = np.asarray(jax.jit(jax.jacrev(f))(x))
    jf = np.asarray(jax.jit(jax.jacfwd(f))(x))
    np.testing.assert_allclose(jf, jr, rtol=1e-12, atol=1e-12)
    keep = np.ones(len(x), bool)
    keep[:4] = False  # the singular set: derivative 0 by convention, not the FD one
    fd = fd_jacobian(f, np.asarray(x))
    rows = np.ones(96, bool)
    rows[:4] = False
    np.testing.assert_allclose(jr[np.ix_(rows, keep)], fd[np.ix_(rows, keep)], rtol=1e-5, atol=1e-6)
    assert np.all(jr[:4] == 0)


@pytest.mark.parametrize("seq", ["XYZ", "zyx", "ZXZ", "yxy"])
def test_euler_box_derivatives_forward_reverse_and_limits(seq):
    # EulerBox.clamp has a hand-written derivative in q (limits' through autodiff): forward and
    # reverse mode agree with each other, with autodiff through the plain pipeline (the base
    # class's clamp of EulerBox._clamp) on every row, gimbal lock, w = 0, identity and -q
    # included, and with central differences away from those sets and the box's faces.
    proper = seq[0].lower() == seq[2].lower()
    mid_c = PI / 2 if proper else 0.0
    rng = np.random.default_rng(31)
    q = random_quats(24, seed=32).reshape(8, 3, 4) * rng.uniform(0.5, 2.0, (8, 3, 1))
    special = jl.euler_to_quat(jnp.array([[0.3, mid_c + PI / 2, 0.2], [0.4, mid_c - PI / 2, -0.1],
                                          [2.9, mid_c + 0.2, -3.0]]), seq)
    q[0] = np.asarray(special)  # gimbal lock at both ends, first / third angle near ±π
    q[1, 0] = [1.0, 0.0, 0.0, 0.0]
    q[1, 1] = [0.0, 0.6, 0.8, 0.0]  # angle π
    q[1, 2] = -q[2, 2]
    # per joint (broadcast over the batch): a box that clamps most rotations, one that holds
    # most, one in between
    lo = np.array([[-1.0, -0.5, -0.8], [-3.0, -1.4, -3.0], [0.2, -0.2, -2.0]])
    hi = np.array([[0.9, 0.6, 1.1], [3.0, 1.4, 3.0], [2.0, 0.4, 0.5]])
    lo[:, 1] += mid_c
    hi[:, 1] += mid_c

    def f(x, plain=False):
        qq, lo_, hi_ = x[:96].reshape(8, 3, 4), x[96:105].reshape(3, 3), x[105:].reshape(3, 3)
        lim = jl.EulerBox(lo_, hi_, seq)
        return (jl.JointLimit.clamp(lim, qq) if plain else lim.clamp(qq)).ravel()

    x = jnp.asarray(np.concatenate([q.ravel(), lo.ravel(), hi.ravel()]))
    jr = np.asarray(jax.jit(jax.jacrev(f))(x))
    jf = np.asarray(jax.jit(jax.jacfwd(f))(x))
    ja = np.asarray(jax.jit(jax.jacrev(lambda x: f(x, plain=True)))(x))
    assert np.all(np.isfinite(jr)) and np.all(np.isfinite(jf))
    np.testing.assert_allclose(jf, jr, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jr, ja, rtol=1e-9, atol=1e-9)
    # central differences on the regular rotations (not the specials above), where no angle is
    # within the FD step of its limit
    e = np.asarray(jl.quat_to_euler(q.reshape(-1, 4), seq)).reshape(8, 3, 3)
    gap = np.minimum(np.abs(e - lo), np.abs(e - hi)).min(-1)
    regular = np.ones((8, 3), bool)
    regular[:2] = False
    regular &= gap > 1e-3
    assert regular.sum() >= 12
    rows = np.repeat(regular.ravel(), 4)
    fd = fd_jacobian(f, np.asarray(x))
    np.testing.assert_allclose(jr[rows], fd[rows], rtol=1e-5, atol=1e-6)
    assert np.abs(jr[rows][:, 96:]).max() > 0.1  # some rows clamped to a limit
    # the violation's tangent goes through that derivative where q has one (the limits' alone
    # through autodiff of the value): the same as autodiff through the plain pipeline (the base
    # class's violation of EulerBox._clamp), forward and reverse, on every row, for q and the
    # limits together and each alone; values identical. (Its own code is the same for every
    # sequence, so one Tait-Bryan and one proper sequence.)
    if seq not in ("XYZ", "ZXZ"):
        return

    def v(x, plain=False, part=slice(None)):
        y = jnp.asarray(x0).at[part].set(x)
        qq, lo_, hi_ = y[:96].reshape(8, 3, 4), y[96:105].reshape(3, 3), y[105:].reshape(3, 3)
        lim = jl.EulerBox(lo_, hi_, seq)
        return (jl.JointLimit._violation(lim, qq) if plain else lim.violation(qq)).ravel()

    x0 = np.asarray(x)
    np.testing.assert_array_equal(v(x), v(x, plain=True))
    va = np.asarray(jax.jit(jax.jacrev(lambda y: v(y, plain=True)))(x))
    vf = np.asarray(jax.jit(jax.jacfwd(v))(x))
    assert np.all(np.isfinite(vf))
    np.testing.assert_allclose(vf, va, rtol=1e-9, atol=1e-9)
    for part in (slice(None), slice(0, 96), slice(96, None)):
        vr = np.asarray(jax.jit(jax.jacrev(lambda y: v(y, part=part)))(x[part]))
        assert np.all(np.isfinite(vr))
        np.testing.assert_allclose(vr, va[:, part], rtol=1e-9, atol=1e-9)


def _clamp_circle_ref(theta, lo, hi):
    """NumPy float64 clamp of angles on the circle to the arc [lo, hi], the nearest end by angle
    (EulerBox's documented rule for the first and third angles)."""
    d = np.mod(theta - lo, 2 * PI)
    w = hi - lo
    out = np.where(d - w < 2 * PI - d, hi, lo)
    out = np.where(d <= w, lo + d, out)
    return np.where((theta >= lo) & (theta <= hi), theta, out)


# every sequence in float64 (the sequence logic); float32's rounding on one sequence of each
# kind (Tait-Bryan / proper, extrinsic / intrinsic), the others being axis permutations of these
_EULER_BOX_CASES = [(s, np.float64) for s in all_seqs()] + [(s, np.float32) for s in ("zyx", "XYZ", "yxy", "ZXZ")]


@pytest.mark.filterwarnings("ignore:Gimbal lock")
@pytest.mark.parametrize("seq, dtype", _EULER_BOX_CASES, ids=[f"{s}-{np.dtype(d).name}" for s, d in _EULER_BOX_CASES])
def test_euler_box_clamp_against_scipy(seq, dtype):
    # Independent reference: SciPy's as_euler (float64), each angle clamped by EulerBox's rule,
    # from_euler. Rotations sampled uniformly and from Euler triples next to every face of the
    # box (inside and outside by 1e-6 .. 0.3 rad) and next to ±π for the first and third angles;
    # boxes with arcs under and over π and limits at ±π. Rotations within 1e-2 rad of gimbal
    # lock are left out (there the first and third angles are ill-conditioned: eps / distance)
    # and so are angles within 1e-3 of the point opposite an arc's midpoint (the tie).
    rng = np.random.default_rng(sum(map(ord, seq)))
    proper = seq[0].lower() == seq[2].lower()
    mid_lo, mid_hi = (0.0, PI) if proper else (-PI / 2, PI / 2)
    boxes = [([-1.0, mid_lo + 0.3, -2.5], [0.8, mid_hi - 0.4, 2.9]),
             ([-PI, mid_lo, 0.5], [PI, mid_lo + 0.7, 1.0]),
             ([2.0, mid_hi - 0.2, -PI], [3.0, mid_hi, -2.0])]
    for lo, hi in boxes:
        lo, hi = np.array(lo), np.array(hi)
        e = [Rotation.random(400, random_state=rng).as_euler(seq)]
        for i in range(3):
            for end in (lo[i], hi[i]):
                t = np.tile(rng.uniform(lo, hi), (60, 1))
                t[:, i] = end + rng.choice([-1, 1], 60) * 10 ** rng.uniform(-6, np.log10(0.3), 60)
                e.append(t)
        t = rng.uniform(lo, hi, (60, 3))
        t[:, 0], t[:, 2] = rng.choice([-1, 1], (2, 60)) * (PI - 10 ** rng.uniform(-6, -1, (2, 60)))
        e.append(t)
        e = np.concatenate(e)
        e[:, 1] = np.clip(e[:, 1], mid_lo, mid_hi)
        e = Rotation.from_euler(seq, e).as_euler(seq)  # SciPy's own triple of each rotation
        q = np.roll(Rotation.from_euler(seq, e).as_quat(), 1, -1)
        lock = np.minimum(np.abs(e[:, 1] - mid_lo), np.abs(e[:, 1] - mid_hi)) < 1e-2
        tie = np.zeros(len(e), bool)
        for i in (0, 2):
            opp = np.mod(e[:, i] - (lo[i] + hi[i]) / 2, 2 * PI) - PI  # e - (midpoint + π), wrapped
            tie |= (np.abs(opp) < 1e-3) & (hi[i] - lo[i] < 2 * PI)
        keep = ~lock & ~tie
        ref_e = e.copy()
        for i in (0, 2):
            ref_e[:, i] = _clamp_circle_ref(e[:, i], lo[i], hi[i])
        ref_e[:, 1] = np.clip(e[:, 1], lo[1], hi[1])
        ref = np.roll(Rotation.from_euler(seq, ref_e).as_quat(), 1, -1)
        lim = jl.EulerBox(lo, hi, seq)
        got = np.asarray(_CLAMP(lim, jnp.asarray(q, dtype)), np.float64)
        err = quat_close_up_to_sign(got, ref)[keep]
        assert keep.sum() > 600
        assert np.all(np.isfinite(got))
        assert (quat_close_up_to_sign(ref, q) > 1e-3)[keep].sum() > 200  # many are moved
        assert err.max() <= (1e-5 if dtype == np.float32 else 1e-13), (seq, lo, hi, err.max())


@pytest.mark.parametrize("kind", KINDS)
def test_debug_nans_finds_none(kind):
    # Under the user's jax_debug_nans, which checks every primitive that runs eagerly (here the
    # gradient of an eager call: its primal runs op by op), no NaN is made on the way, as none
    # comes out: the hull limits had stopped with "invalid value (nan) encountered" (a NaN
    # constant for non-finite points, made outside any jit).
    lim = make_limit(kind, np.random.default_rng(3))
    q = jnp.asarray(np.concatenate([random_quats(64, seed=5), singular_quats()]))
    with jax.debug_nans(True):
        g = jax.grad(lambda lm, x: jnp.sum(lm.violation(x)), argnums=(0, 1))(lim, q)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(g))


def test_bad_input_errors():
    with pytest.raises(ValueError, match="lower must be <= upper"):
        jl.Hinge(1.0, -1.0)
    with pytest.raises(ValueError, match=r"upper must lie in \[-3.14159, 3.14159\]"):
        jl.Hinge(0.0, 4.0)
    with pytest.raises(ValueError, match="swing must lie in"):
        jl.SwingTwist((-1, 1), (0.0, 1.0))
    with pytest.raises(ValueError, match="swing must lie in"):
        jl.SwingTwist((-1, 1), (1.0, 4.0))
    with pytest.raises(ValueError, match="twist must be finite"):
        jl.SwingTwist((np.nan, 1), (1.0, 1.0))
    with pytest.raises(ValueError, match="twist must be a pair"):
        jl.SwingTwist((-1, 0, 1), (1.0, 1.0))
    with pytest.raises(ValueError, match=r"twist\[0\] must be <= twist\[1\]"):
        jl.EllipticCylinder((1, -1), (1.0, 1.0))
    with pytest.raises(ValueError, match="angles must have shape"):
        jl.Ellipsoid((1.0, 1.0))
    with pytest.raises(ValueError, match="space must be"):
        jl.SwingTwist((-1, 1), (1, 1), space="euler")
    with pytest.raises(ValueError, match="twist_axis"):
        jl.SwingTwist((-1, 1), (1, 1), twist_axis="w")
    with pytest.raises(ValueError, match=r"lower\[1\] must lie in"):
        jl.EulerBox([-1, -2, -1], [1, 1, 1], "XYZ")
    with pytest.raises(ValueError, match="frame must be a unit quaternion"):
        jl.SwingTwist((-1, 1), (1, 1), frame=[2.0, 0, 0, 0])
    with pytest.raises(ValueError, match="twist must be real numbers, got dtype complex"):
        jl.SwingTwist(np.array([-1, 1j]), (1, 1))
    with pytest.raises(ValueError, match="points must be real numbers"):
        jl.ConvexHull(np.eye(3) * (1 + 0j))
    lim = jl.SwingTwist((-1, 1), (1, 1))
    with pytest.raises(TypeError, match="q must be real, got dtype complex"):
        lim.clamp(np.array([1, 0, 0, 1j]))  # a cast would drop the imaginary part
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        lim.clamp(jnp.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        jax.jit(lambda x: lim.clamp(x))(jnp.zeros(3))


_SWING_PTS = [[0.2, 0], [0, 0.3], [-0.2, -0.1]]


def test_from_degrees_traced():
    """``from_degrees`` with traced numbers (a limit learned in degrees, built inside jit / grad)
    gives the limit of the radians and the gradient times π/180; NumPy's conversion had raised a
    TracerArrayConversionError (SwingHull had no ``from_degrees``)."""
    q = jnp.asarray(random_quats(64, seed=21))
    makers = {  # (from degrees, from radians) of one parameter a
        "Hinge": (lambda a: jl.Hinge.from_degrees(-a, a / 2, "y"), lambda a: jl.Hinge(-a, a / 2, "y")),
        "EulerBox": (lambda a: jl.EulerBox.from_degrees(-a * jnp.ones(3), a * jnp.array([1.0, 0.5, 1]), "zyx"),
                     lambda a: jl.EulerBox(-a * jnp.ones(3), a * jnp.array([1.0, 0.5, 1]), "zyx")),
        "SwingTwist": (lambda a: jl.SwingTwist.from_degrees((-a, a), (a, (a / 2, a)), space="mrp"),
                       lambda a: jl.SwingTwist((-a, a), (a, (a / 2, a)), space="mrp")),
        "EllipticCylinder": (lambda a: jl.EllipticCylinder.from_degrees((-a, a / 3), (a, a / 2)),
                             lambda a: jl.EllipticCylinder((-a, a / 3), (a, a / 2))),
        "Ellipsoid": (lambda a: jl.Ellipsoid.from_degrees(jnp.stack([a, a / 2, a / 3])),
                      lambda a: jl.Ellipsoid(jnp.stack([a, a / 2, a / 3]))),
        "SwingHull": (lambda a: jl.SwingHull.from_degrees((-a, a / 2), _SWING_PTS, twist_axis="z"),
                      lambda a: jl.SwingHull((-a, a / 2), _SWING_PTS, twist_axis="z")),
    }
    deg = 70.0
    for name, (from_deg, from_rad) in makers.items():
        loss_deg = jax.jit(jax.value_and_grad(lambda a: jnp.sum(from_deg(a).violation(q))))  # noqa: B023
        loss_rad = jax.jit(jax.value_and_grad(lambda a: jnp.sum(from_rad(a).violation(q))))  # noqa: B023
        (v_d, g_d), (v_r, g_r) = loss_deg(deg), loss_rad(np.deg2rad(deg))
        np.testing.assert_allclose(v_d, v_r, rtol=1e-12, err_msg=name)
        np.testing.assert_allclose(g_d, g_r * np.pi / 180, rtol=1e-9, err_msg=name)
        assert g_d != 0, name
        np.testing.assert_array_equal(_CLAMP(from_deg(deg), q), _CLAMP(from_deg(jnp.asarray(deg)), q), err_msg=name)


def test_full_ranges_in_float32():
    """With JAX's default float32, π rounds up (3.1415927 > π): limits of ±π (and ±π/2 for the
    middle Euler angle), as arrays or from degrees, must validate (they raised a ValueError)
    and contain every rotation (Hinge: every twist); a value just past the margin still raises."""
    with jax.enable_x64(False):
        pi = np.float32(np.pi)
        q = jnp.asarray(random_quats(500, seed=8), jnp.float32)
        full = [jl.EulerBox.from_degrees([-180, -90, -180], [180, 90, 180], "XYZ"),
                jl.EulerBox(jnp.array([-pi, 0, -pi]), jnp.array([pi, pi, pi]), "ZXZ"),
                jl.SwingTwist((-pi, pi), (pi, pi)),
                jl.SwingTwist.from_degrees((-180, 180), (180, 180), space="mrp", order="twist_swing"),
                jl.EllipticCylinder((-pi, pi), (pi, pi)), jl.Ellipsoid((pi, pi, pi))]
        for lim in full:  # (gradients at ±π: test_limits_at_pi_on_the_singular_set)
            assert all(a.dtype == jnp.float32 for a in jax.tree_util.tree_leaves(lim))
            assert bool(lim.contains(q).all()), lim
        for hinge in (jl.Hinge(-pi, pi), jl.Hinge.from_degrees(-180, 180, "z")):
            twist = jl.swing_twist(q, hinge.axis)[1]
            assert np.all(quat_close_up_to_sign(np.asarray(hinge.clamp(q)), np.asarray(twist)) <= 1e-6)
        with pytest.raises(ValueError, match=r"upper must lie in \[-3.14159, 3.14159\]"):
            jl.Hinge(0.0, np.float32(3.1416))
        with pytest.raises(ValueError, match="swing must lie in"):
            jl.SwingTwist((-1, 1), (1.0, np.float32(3.1416)))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_limits_at_pi_on_the_singular_set(dtype):
    """Limits at exactly ±π (twist, Euler angles) and π (swing and ellipsoid radii) on the
    singular rotations: finite values and gradients. (EllipticCylinder with twist ±π had NaN
    gradients at 180° about its axis: the unit-ball shrink took sqrt(0) there.)"""
    q = np.concatenate([singular_quats(), random_quats(200, seed=9)]).astype(dtype)
    limits = [jl.EllipticCylinder((-PI, PI), (PI, 1e-6)), jl.EllipticCylinder((-PI, PI), (1.0, 1.0), twist_axis="z")]
    limits += [jl.SwingTwist((-PI, PI), (PI, PI), space="expmap"), jl.Ellipsoid((PI, PI, PI)),
               jl.Ellipsoid((PI, 1e-6, PI)), jl.EulerBox([-PI, -PI / 2, -PI], [PI, PI / 2, PI], "zyx")]
    for lim in limits:
        c, v, _, *g = forward_and_grad(lim, q)
        assert np.all(np.isfinite(c)) and np.all(np.isfinite(v)), lim
        assert _finite(g), lim


_VJP = jax.jit(lambda lim, x, w: jax.vjp(lim.clamp, x)[1](w)[0])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_admissible_rotations_near_pi_come_back_unchanged(dtype):
    """Limits that contain every rotation, on rotations within 0.5 rad of π: the clamp is q itself
    to a few eps, and its gradient the normalization's. (w had been rebuilt as sqrt(1 - |c|²),
    which resolves it only to about eps/w: admissible rotations moved by up to 6e-5 in float32
    and 5e-10 in float64, 240-680 eps, and the volume limits' gradients were off by up to 4e5
    eps relative; now w' = sqrt(w² + Σ (v_i - c_i)(v_i + c_i)), see _maps._qvec_w_moved.)"""
    eps = np.finfo(dtype).eps
    q = near_pi_quats(PAD, 11).astype(dtype)
    qn = np.asarray(jl.quat_normalize(q))
    w = np.random.default_rng(12).normal(size=q.shape).astype(dtype)
    g_ref = np.asarray(jax.vjp(jl.quat_normalize, jnp.asarray(q))[1](jnp.asarray(w))[0], np.float64)
    volume = [jl.Ellipsoid((PI, PI, PI)), jl.EllipticCylinder((-PI, PI), (PI, PI), twist_axis="y")]
    swing = [jl.SwingTwist((-PI, PI), (PI, PI)),
             jl.SwingTwist((-PI, PI), (PI, PI), twist_axis="z", order="twist_swing")]
    for lim in volume + swing:
        c = forward(lim, q)[0]
        assert np.abs(c - qn).max() <= 8 * eps, lim
    for lim in volume:  # (SwingTwist's gradient here is bounded by the decomposition's conditioning)
        g = np.asarray(_VJP(lim, q, w), np.float64)
        rel = np.abs(g - g_ref).max(1) / np.abs(g_ref).max(1)
        assert rel.max() <= 1e4 * eps, (lim, rel.max() / eps)


# Powers of two within the scales the README states for non-unit q (float32 |q| in about
# 1e-9..1e9, float64 1e-75..1e75), where every product of the normalization stays normal.
_SCALES = {np.float32: [-30, -10, 10, 30], np.float64: [-249, -100, 100, 249]}


@pytest.mark.parametrize("kind", KINDS)
def test_scale_invariance(kind):
    """``clamp(2^k q) == clamp(q)`` and ``violation`` bit for bit (the normalization's sqrt and
    divide are exact under a power of two), and the gradient w.r.t. q is ``2^-k`` times q's (the
    one w.r.t. the limit the same), to rounding, over the scales of ``_SCALES``."""
    lim = make_limit(kind, np.random.default_rng(3))  # test_zero_nonfinite_and_nonunit's: one compile
    base = np.concatenate([random_quats(100, seed=6), singular_quats()])
    base[np.abs(base) < 1e-12] = 0  # SciPy's roundoff (6e-17), squared, would be subnormal at 2^-30
    for dtype, scales in _SCALES.items():
        q = base.astype(dtype)
        c, v, _, g_lim, g_q = forward_and_grad(lim, q)
        for k in scales:
            c_k, v_k, _, g_lim_k, g_q_k = forward_and_grad(lim, q * dtype(2.0) ** k)
            np.testing.assert_array_equal(c_k, c, err_msg=f"{dtype.__name__} 2^{k}")
            np.testing.assert_array_equal(v_k, v, err_msg=f"{dtype.__name__} 2^{k}")
            rel = 1e-6 if dtype == np.float32 else 1e-14  # products with 2^-k may be subnormal
            for a, b in zip(g_lim_k + [g_q_k * dtype(2.0) ** k], g_lim + [g_q]):
                np.testing.assert_allclose(a, b, rtol=0, atol=rel * max(1.0, np.abs(b).max()),
                                           err_msg=f"{dtype.__name__} 2^{k}")


@pytest.mark.parametrize("kind", KINDS)
def test_zero_nonfinite_and_nonunit(kind):
    lim = make_limit(kind, np.random.default_rng(3))
    bad = np.array([[0.0, 0, 0, 0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 0]])
    # padded with NaN rows: a batch of bad rotations only (loops stop on non-finite lanes)
    assert np.all(np.isnan(forward(lim, bad, fill=(np.nan, 0, 0, 1))[0]))
    q = random_quats(50, seed=4)
    # rounding of the normalization moves w by eps; qvec-based limits rebuild w to sqrt(eps)
    assert quat_close_up_to_sign(forward(lim, 3.0 * q)[0], forward(lim, q)[0]).max() <= 1e-12 + 4 * np.sqrt(8 * 2.2e-16)
    # out of the normalized range (README): whole rows NaN, never a wrong clamp (float32 q at
    # 2^-60 had been clamped to rotations up to 0.5 off), with zero gradients w.r.t. q; the
    # rows just inside still clamp as at unit scale
    for dtype, ks in ((np.float32, (-60, -52, 62, 70)), (np.float64, (-500, -486, 510, 600))):
        for k in ks:
            c, v, _, _, g_q = forward_and_grad(lim, (q * 2.0**k).astype(dtype))
            assert np.all(np.isnan(c)) and np.all(np.isnan(v)), (dtype, k)
            assert np.all(g_q == 0), (dtype, k)
        near = [-50, 60] if dtype == np.float32 else [-480, 505]
        ref = forward(lim, q.astype(dtype))[0]
        for k in near:
            np.testing.assert_array_equal(forward(lim, (q * 2.0**k).astype(dtype))[0], ref)


# every limit class (SwingTwist in two of its spaces and orders), bfloat16; float16 where it had
# failed (the ellipse projection's start)
_NARROW_KINDS = ["hinge", "euler", "cylinder", "ellipsoid", "hull", "swinghull", "swing-qvec-swing_twist",
                 "swing-expmap-twist_swing"]


@pytest.mark.parametrize("kind", _NARROW_KINDS)
def test_narrow_floats_are_computed_in_float32(kind):
    """float16 / bfloat16 rotations are clamped in float32 and come back in their own dtype, with
    gradients in it (before: EllipticCylinder and SwingTwist failed with a bitcast error in the
    ellipse projection's start, and bfloat16 clamps of other limits were up to 1.25 off); limits
    with narrow numbers are used in float32."""
    lim = make_limit(kind, np.random.default_rng(3))  # as test_zero_nonfinite_and_nonunit's: its float32 compiles
    q = np.concatenate([random_quats(40, seed=12), singular_quats()])
    for dtype in (jnp.bfloat16,) + ((jnp.float16,) if kind == "swing-qvec-swing_twist" else ()):
        qn = q.astype(dtype)
        c, v, inside, g_lim, g_q = forward_and_grad(lim, qn)
        c32, v32, inside32, _, g_q32 = forward_and_grad(lim, qn.astype(np.float32))  # the same numbers
        assert c.dtype == v.dtype == g_q.dtype == dtype
        # within one unit of the dtype of the float32 program's values (two programs: their
        # float32 roundings may differ, a violation of 3e-8 against 0, say)
        eps = float(jnp.finfo(dtype).eps)
        for a, b in ((c, c32), (v, v32)):
            np.testing.assert_allclose(a.astype(np.float32), b, rtol=eps, atol=1e-6)
        assert np.mean(inside == inside32) >= 0.99
        assert _finite((g_lim, g_q.astype(np.float32)))
        # the loss's weights are rounded to the dtype too: agreement to its precision, on the
        # uniform rotations (on the singular set, w ~ 1e-17 at angle π, a gradient of ~1e9 is
        # as sensitive as it is large)
        g, g32 = g_q[:40].astype(np.float32), g_q32[:40]
        np.testing.assert_allclose(g, g32, rtol=0, atol=8 * eps * max(1.0, np.abs(g32).max()))
    if kind not in ("hinge", "swing-qvec-swing_twist"):
        return
    narrow = jax.tree_util.tree_map(lambda a: a.astype(jnp.bfloat16) if eqx.is_inexact_array(a) else a, lim)
    rounded = jax.tree_util.tree_map(lambda a: a.astype(np.float32) if eqx.is_inexact_array(a) else a, narrow)
    q32 = q.astype(np.float32)
    np.testing.assert_array_equal(forward(narrow, q32)[0], forward(rounded, q32)[0])


@pytest.mark.parametrize("kind", KINDS)
def test_strict_rank_promotion(kind):
    """Under a user's ``jax_numpy_rank_promotion="raise"`` the limits still broadcast internally
    (every limit had failed with "could not be broadcast together"), while the user's own code
    keeps the setting; one limit per joint too."""
    lim = make_limit(kind, np.random.default_rng(3))  # as test_zero_nonfinite_and_nonunit's: its compiles
    q = random_quats(50, seed=4).astype(np.float32)
    ref = forward_and_grad(lim, q)
    with jax.numpy_rank_promotion("raise"):
        got = forward_and_grad(lim, q)
        with pytest.raises(ValueError, match="rank_promotion"):
            jnp.ones((3, 4)) * jnp.ones(4)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_array_equal(a, b)
    if kind == "swing-qvec-swing_twist":
        lims = jl.SwingTwist((-jnp.ones(4), jnp.ones(4)), (jnp.ones(4), jnp.ones(4)))
        with jax.numpy_rank_promotion("raise"):
            assert np.all(np.isfinite(jax.grad(lambda li: li.violation(q[:48].reshape(12, 4, 4)).sum())(lims).swing))


def test_batched_limits_and_jit_spellings():
    rng = np.random.default_rng(0)
    n = 7
    lims = jl.SwingTwist(
        twist=(jnp.asarray(rng.uniform(-1, 0, n)), jnp.asarray(rng.uniform(0, 1, n))),
        swing=(jnp.asarray(rng.uniform(0.2, 1, n)), jnp.asarray(rng.uniform(0.2, 1, n))),
    )
    q = jnp.asarray(random_quats(n, seed=1))
    out = jax.jit(jax.vmap(lambda lim, x: lim.clamp(x)))(lims, q)  # eager vmap: op by op
    for i in range(n):
        one = jl.SwingTwist((lims.twist[i, 0], lims.twist[i, 1]), (lims.swing[i, 0, 1], lims.swing[i, 1, 1]))
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(one.clamp(q[i])), atol=1e-14)
    # broadcasting: one limit per joint without vmap
    np.testing.assert_allclose(np.asarray(lims.clamp(q)), np.asarray(out), atol=1e-14)
    lim = jl.SwingTwist((-1, 1), (0.5, 0.7))
    ref = np.asarray(lim.clamp(q))
    np.testing.assert_allclose(np.asarray(jax.jit(lim.clamp)(q)), ref, atol=1e-14)
    np.testing.assert_allclose(np.asarray(eqx.filter_jit(lim.clamp)(q)), ref, atol=1e-14)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda l_, x: l_.clamp(x))(lim, q)), ref, atol=1e-14)
    np.testing.assert_allclose(np.asarray(jax.jit(lim.violation)(q)), np.asarray(lim.violation(q)), atol=1e-14)


def _limit_with_batch(kind: str, shape: tuple[int, ...], rng) -> jl.JointLimit:
    """A limit of ``kind`` with numbers of batch ``shape`` (one limit per element)."""
    u = lambda a, b, tail=(): jnp.asarray(rng.uniform(a, b, shape + tail))  # noqa: E731
    twist = (u(-1.2, -0.1), u(0.1, 1.2))
    if kind == "Hinge":
        return jl.Hinge(*twist)
    if kind == "EulerBox":
        return jl.EulerBox(u(-1.2, -0.1, (3,)), u(0.1, 1.2, (3,)))
    if kind == "SwingTwist":
        f = random_quats(max(1, int(np.prod(shape))), seed=int(rng.integers(1 << 30))).reshape(shape + (4,))
        return jl.SwingTwist(twist, (u(0.2, 1.5), u(0.2, 1.5)), space="mrp", frame=jnp.asarray(f))
    if kind == "EllipticCylinder":
        return jl.EllipticCylinder(twist, (u(0.2, 1.5), u(0.2, 1.5)), twist_axis="y")
    if kind == "Ellipsoid":
        return jl.Ellipsoid(u(0.2, 1.5, (3,)))
    pts = np.array([[0.5, 0.1], [-0.2, 0.6], [-0.4, -0.3], [0.3, -0.5]])
    return jl.SwingHull(twist, pts, order="twist_swing")


# (q's batch shape, the limit's batch shape, the layout _batched gives the broadcast batch)
_LAYOUT_CASES = [
    ((8, 4), (4,), ("rv", (2, 16), 4)),  # a limit per joint, few joints: 4 frames to a row
    ((6, 4), (4,), ("rv", (1, 24), 6)),  # the first divisor of 6 from 4
    ((17, 4), (4,), ("rv", (17, 4), 1)),  # none up to 16: as it is
    ((3, 17), (17,), ("rv", (3, 17), 1)),  # many joints: as it is
    ((20, 3), (20, 1), ("vr", (20, 3), 1)),  # a limit per frame
    ((4, 5), (), ("flat", (20,), 1)),  # one limit
    ((4,), (3, 4), ("flat", (12,), 1)),  # a limit per rotation, q broadcast
    ((1, 5), (5,), ("flat", (5,), 1)),  # axes of size 1 dropped
    ((1, 5, 1), (5,), ("rv", (1, 25), 5)),  # q broadcast along its last batch axis
    ((2, 17, 3), (17, 1), None),  # interleaved: as it is
    ((0, 4), (4,), None),  # empty
    ((7,), (7,), None),  # one axis
]


@pytest.mark.parametrize("qb, pb, layout", _LAYOUT_CASES)
def test_batch_layout(qb, pb, layout):
    from jaxlimits._limits import _batch_layout

    b = jnp.broadcast_shapes(qb, pb)
    assert _batch_layout(b, pb) == layout
    if layout and layout[2] > 1:  # limits that keep the frames apart
        assert _batch_layout(b, pb, regroup=False) == ("rv", tuple(x for x in b if x > 1), 1)


@pytest.mark.parametrize("kind", ["Hinge", "EulerBox", "SwingTwist", "EllipticCylinder", "Ellipsoid", "SwingHull"])
def test_batch_layouts_match_one_rotation_at_a_time(kind):
    # clamp, violation and their gradients (w.r.t. q and the limit's numbers) on broadcast
    # batches, in every layout, against vmap over the fully broadcast, flattened batch (where
    # each call sees one rotation and one limit); float64; the regrouped case on the singular set
    rng = np.random.default_rng(sum(map(ord, kind)))
    # every layout for one limit; for the others the repeated one (with gradients) and the
    # per-frame one (the hull's GJK compiles slowly: the first only)
    # (the cases that differ from others only in k, and the one-axis one, left out)
    pick = (0, 3, 4, 5, 6, 7, 8, 9, 10) if kind == "SwingTwist" else (0,) if kind == "SwingHull" else (0, 4)
    cases = [_LAYOUT_CASES[i] for i in pick]

    def one(lim, fields, x):  # one rotation, one limit
        lim = eqx.tree_at(lambda m: [getattr(m, k) for k in lim._event_ndims if getattr(m, k) is not None], lim, fields)
        return lim.clamp(x), lim.violation(x)

    def flattened(lim, q, xp):  # the broadcast batch shape b, and the limit's fields and q over
        # it, flattened to (prod(b), ...) each (xp: jnp traced, np for the padded reference)
        names = [k for k in lim._event_ndims if getattr(lim, k) is not None]
        arrays = [getattr(lim, k) for k in names] + [q]
        events = [a.shape[a.ndim - e:] for a, e in zip(arrays, [lim._event_ndims[k] for k in names] + [1])]
        b = np.broadcast_shapes(*[a.shape[: a.ndim - len(e)] for a, e in zip(arrays, events)])
        flat = [xp.broadcast_to(a, b + e).reshape((-1,) + e) for a, e in zip(arrays, events)]
        return names, b, flat[:-1], flat[-1]

    def reference(lim, q):
        _, b, fields, x = flattened(lim, q, jnp)
        c, v = jax.vmap(one, in_axes=(None, 0, 0))(lim, fields, x)
        return c.reshape(b + (4,)), v.reshape(b)

    one_by_one = jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))

    def reference_values(lim, q):  # the same, flattened in NumPy and padded to 128 rows (with
        # the first row): one compile per kind instead of one per layout
        names, b, fields, x = flattened(lim, np.asarray(q), np)
        m = int(np.prod(b))
        if m == 0:
            return np.zeros(b + (4,)), np.zeros(b)
        pad = lambda a: np.concatenate([a, np.repeat(a[:1], 128 - m, 0)])  # noqa: E731
        fields, x = [pad(a) for a in fields], pad(x)
        template = eqx.tree_at(lambda t: [getattr(t, k) for k in names], lim, [a[0] for a in fields])
        c, v = one_by_one(template, fields, x)
        return np.asarray(c)[:m].reshape(b + (4,)), np.asarray(v)[:m].reshape(b)

    def loss(f, lim, q, w):
        c, v = f(lim, q)
        return jnp.sum(c * w) + jnp.sum(jnp.sin(3 * v))

    ours = jax.jit(lambda lim, q: (lim.clamp(q), lim.violation(q)))
    for qb, pb, _ in cases:
        lim = _limit_with_batch(kind, pb, rng)
        m = int(np.prod(qb))
        q = jnp.asarray(random_quats(max(1, m), seed=len(qb) + sum(qb))[:m].reshape(qb + (4,)))
        if qb == (8, 4):  # the singular set, each row beside its negative: identity, 180° about
            # each axis, tiny and near-π angles, w = 0, the x-swing singularity (w = x = 0)
            t = np.linspace(0, np.pi, 8, endpoint=False)
            rows = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [np.cos(5e-9), np.sin(5e-9), 0, 0],
                    [np.cos(np.pi / 2 - 5e-8), 0, np.sin(np.pi / 2 - 5e-8), 0], [0, 0.6, 0, 0.8], [0, 0.48, 0.6, 0.64]]
            rows += [[0, 0, np.cos(a), np.sin(a)] for a in t]
            q = jnp.asarray(np.concatenate([rows, -np.asarray(rows)]).reshape(qb + (4,)))
        c, v = ours(lim, q)
        c_ref, v_ref = reference_values(lim, q)
        assert c.shape == c_ref.shape and v.shape == v_ref.shape
        np.testing.assert_allclose(np.asarray(c), np.asarray(c_ref), atol=1e-12, err_msg=f"{qb} {pb}")
        np.testing.assert_allclose(np.asarray(v), np.asarray(v_ref), atol=1e-12, err_msg=f"{qb} {pb}")
        if qb == (8, 4) and kind != "SwingHull":  # gradients with the limit's numbers repeated (the
            # hull's: its twist is SwingTwist's, and GJK's derivative compiles slowly)
            w = jnp.asarray(rng.normal(size=c.shape))
            g = jax.jit(jax.grad(lambda l_, x: loss(ours, l_, x, w), argnums=(0, 1)))(lim, q)
            g_ref = jax.jit(jax.grad(lambda l_, x: loss(reference, l_, x, w), argnums=(0, 1)))(lim, q)
            for a, r in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
                assert a.shape == r.shape and np.all(np.isfinite(np.asarray(a)))
                np.testing.assert_allclose(np.asarray(a), np.asarray(r), atol=1e-10, rtol=1e-10)


def test_tangent_piece_counts():
    from jaxlimits._limits import _PIECE, _pieces

    assert _PIECE == 65536
    assert _pieces(10**6, 1) == 16 and _pieces(10**7, 1) == 160 and _pieces(2**20, 1) == 16
    assert _pieces(62500, 16) == 20  # (250000, 4) frames x joints regrouped to rows of 16
    assert _pieces(2 * _PIECE - 1, 1) == 1 and _pieces(2 * _PIECE, 1) == 2  # small batches whole
    assert _pieces(1_000_003, 1) == 1  # a prime: no even split, whole
    assert _pieces(4 * 65537, 1) == 1  # pieces of 65537 rotations would start unaligned: whole


def test_tangent_in_pieces_matches_the_whole_batch(monkeypatch):
    # with _PIECE = 16 the 80-rotation batches' tangents run in 5 pieces (a scan of length 5 in
    # the linearization, none in the value's computation): values, reverse mode w.r.t. the
    # limit's numbers and q together, forward mode along q alone and along the limit's numbers
    # alone (the symbolic-zero paths; violation's there), and once forward over reverse, against
    # the whole batch; float64
    import jaxlimits._limits as L

    rng = np.random.default_rng(7)
    # (kind, q's batch shape, the limit's, in pieces): one axis and one limit; a limit per joint
    # (rows of 4 frames x 4 joints); a limit per frame, which varies along the rows; the other
    # kinds' switch (EllipticCylinder's values take the same path as SwingTwist's: not compared)
    cases = [("SwingTwist", (80,), (), True), ("SwingTwist", (20, 4), (4,), True),
             ("SwingTwist", (4, 20), (4, 1), False), ("EllipticCylinder", (80,), (), True),
             ("Ellipsoid", (80,), (), False), ("SwingHull", (80,), (), False)]
    for i, (kind, qb, pb, in_pieces) in enumerate(cases):
        lim = _limit_with_batch(kind, pb, rng)
        q = jnp.asarray(random_quats(80, seed=len(qb)).reshape(qb + (4,)))
        w, dq = (jnp.asarray(rng.normal(size=q.shape)) for _ in range(2))
        dlim = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), lim)

        def loss(l_, x):
            return jnp.sum(l_.clamp(x) * w)

        def every(l_, x, i=i):
            out = [l_.clamp(x), jax.grad(loss, argnums=(0, 1))(l_, x), jax.jvp(lambda y: l_.clamp(y), (x,), (dq,)),
                   jax.jvp(lambda m: m.violation(x), (l_,), (dlim,))]
            return out + [jax.jvp(lambda y: jax.grad(loss, argnums=1)(l_, y), (x,), (dq,))] if i == 0 else out

        monkeypatch.setattr(L, "_PIECE", 16)
        n_value = scan_lengths(jax.make_jaxpr(lambda l_, x: l_.clamp(x))(lim, q))
        grad_jaxpr = jax.make_jaxpr(jax.grad(loss))(lim, q)
        n_grad = scan_lengths(grad_jaxpr)
        assert (5 in n_grad) == in_pieces and 5 not in n_value, (kind, qb, pb, n_value, n_grad)
        if in_pieces:
            # SwingTwist's pieces take the value's Newton multipliers: no Newton loop (the scan
            # of its H steps, default_steps − _FIRST[2]) inside the pieces' scan;
            # EllipticCylinder's solve their own
            h_steps = jl.default_steps(2, q.dtype) - _FIRST[2]
            inner = [scan_lengths(e.params["jaxpr"]) for e in eqns(grad_jaxpr)
                     if e.primitive.name == "scan" and e.params["length"] == 5]
            assert inner and all((h_steps in n) == (kind != "SwingTwist") for n in inner), inner
        if not in_pieces or kind != "SwingTwist":
            continue
        got = jax.jit(every)(lim, q)
        monkeypatch.setattr(L, "_PIECE", 0)
        ref = jax.jit(lambda l_, x: every(l_, x))(lim, q)
        # violation's tangent only off the boundary: on it (a rotation inside, its violation
        # ~1e-16, the angle of the recomposition's rounding) |v| has a kink and the tangent
        # follows the rounding, which differs between the two computations
        off = np.asarray(ref[3][0]) > 1e-9
        ref[3], got[3] = (ref[3][0], ref[3][1][off]), (got[3][0], got[3][1][off])
        for a, r in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            assert a.shape == r.shape and np.all(np.isfinite(np.asarray(a)))
            np.testing.assert_allclose(np.asarray(a), np.asarray(r), atol=1e-11, rtol=1e-11, err_msg=f"{kind} {qb}")


@pytest.mark.parametrize("kind", ["swing-expmap-twist_swing", "cylinder"])
def test_tangent_in_pieces_finite_on_the_singular_set(kind, dtype, monkeypatch):
    # the singular set (identity, 180° swings, q and -q, near-π rotations: 498 rotations, plus 22
    # random) with _PIECE = 104: 520 rows in 5 pieces (a scan of length 5; the Newton loops'
    # are 6 and 8). Reverse mode w.r.t. the limit and q and
    # forward mode along q are finite in every entry. (Not compared with the whole batch: at
    # these rows the gradient has kinks whose side follows the rounding.)
    import jaxlimits._limits as L

    monkeypatch.setattr(L, "_PIECE", 104)
    lim = make_limit(kind, np.random.default_rng(5))
    q = jnp.asarray(np.concatenate([singular_quats(), random_quats(22, seed=3)]), dtype)
    w = jnp.cos(3 * q)

    def every(l_, x):
        loss = lambda m, y: jnp.sum(m.clamp(y) * w) + jnp.sum(m.violation(y))  # noqa: E731
        return jax.grad(loss, argnums=(0, 1))(l_, x), jax.jvp(lambda y: l_.clamp(y), (x,), (w,))

    traced = jax.jit(every).trace(lim, q)  # one trace for the jaxpr check and the run
    assert 5 in scan_lengths(traced.jaxpr)
    for leaf in jax.tree.leaves(traced.lower().compile()(lim, q)):
        assert np.all(np.isfinite(np.asarray(leaf))), kind


def test_batch_shapes_that_do_not_broadcast():
    lim = jl.SwingTwist((jnp.zeros(5) - 1, jnp.ones(5)), (0.5, 0.7))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\).*\(5,\).*\(3, 4\)"):
        lim.clamp(jnp.zeros((3, 4)))
    with pytest.raises(ValueError, match="do not broadcast"):
        frames = jnp.tile(jnp.array([1.0, 0, 0, 0]), (3, 1))
        jl.SwingTwist((jnp.zeros(5) - 1, jnp.ones(5)), (0.5, 0.7), frame=frames).clamp(jnp.zeros((4,)))


def _compiles(f):
    """Number of XLA compiles while running ``f()``."""
    seen = []

    def listen(event, *_, **__):
        if event == "/jax/core/compile/backend_compile_duration":
            seen.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        jax.block_until_ready(f())
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    return len(seen)


def test_eager_calls_compile_once_per_kind_and_shape():
    # Eager calls of the public functions go through one cached jax.jit: a second call, with
    # another limit of the same kind and shapes (and another atol), compiles nothing (a while
    # loop or scan called op by op recompiles its body on every call), and gives what the
    # traced function gives.
    rng = np.random.default_rng(31)
    q = random_quats(50, seed=32)
    for kind in ("cylinder", "swing-qvec-swing_twist"):  # a scan, a fori_loop (GJK's while: below)
        a, b = (make_limit(kind, np.random.default_rng(40)), make_limit(kind, np.random.default_rng(40)))
        b = jax.tree_util.tree_map(lambda x: x * 0.9 if eqx.is_array(x) else x, b)  # other numbers
        assert _compiles(lambda: (a.clamp(q), a.violation(q), a.contains(q, atol=1e-2))) >= 1
        assert _compiles(lambda: (b.clamp(q), b.violation(q), b.contains(q, atol=1e-3))) == 0, kind
        np.testing.assert_array_equal(np.asarray(b.clamp(q)), np.asarray(_CLAMP(b, jnp.asarray(q))))
    x = rng.normal(size=(20, 2)) * 3
    assert _compiles(lambda: jl.project_ellipse(x, np.array([0.5, 0.2]))) >= 1
    assert _compiles(lambda: jl.project_ellipse(x * 2, np.array([0.3, 0.4]))) == 0
    # list and tuple input: converted, the same result
    np.testing.assert_array_equal(np.asarray(jl.project_ellipse(x.tolist(), (0.3, 0.4))),
                                  np.asarray(jl.project_ellipse(x, np.array([0.3, 0.4]))))
    shape = jl.Polytope(rng.normal(size=(6, 3)))
    assert _compiles(lambda: jl.project_convex(rng.normal(size=(9, 3)), shape)) >= 1
    assert _compiles(lambda: jl.project_convex(rng.normal(size=(9, 3)), jl.Polytope(rng.normal(size=(6, 3))))) == 0
    # the maps: strings and ints static, vectors traced (another axis vector compiles nothing)
    qj = jnp.asarray(q)
    e = jl.quat_to_euler(q, "ZYX")
    assert _compiles(lambda: jl.quat_to_euler(q[::-1], "ZYX")) == 0
    np.testing.assert_array_equal(np.asarray(e), np.asarray(jax.jit(jl.quat_to_euler, static_argnums=1)(qj, "ZYX")))
    by_name, by_index = jl.swing_twist(q, "z"), jl.swing_twist(q, 2)
    np.testing.assert_array_equal(np.asarray(by_name[0]), np.asarray(by_index[0]))
    by_vec = jl.swing_twist(q, (0.0, 0.0, 1.0))
    np.testing.assert_allclose(np.asarray(by_vec[1]), np.asarray(by_name[1]), atol=1e-12)
    assert _compiles(lambda: jl.swing_twist(q, (0.0, 0.6, 0.8))) == 0
    # a Python int where a number is meant is traced too: another value compiles nothing
    th = rng.uniform(-3, 3, 30)
    jl.clamp_angle(th, -1, 1)
    assert _compiles(lambda: jl.clamp_angle(th, -2, 2)) == 0
    # wrong shapes still fail with the expected shape named
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        a.clamp(np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        jl.quat_to_euler(np.zeros((3, 3)), "XYZ")


def test_package_ships_its_type_marker():
    """``py.typed`` (PEP 561) sits in the package, so type checkers read the annotations of an
    installed jaxlimits (hatchling's wheel takes every file under ``jaxlimits/``)."""
    import importlib.resources

    assert importlib.resources.files("jaxlimits").joinpath("py.typed").is_file()


def test_euler_box_takes_no_angle_per_rotation():
    # EulerBox works on half-angle unit vectors: in the clamp and its gradient, no atan2, sin,
    # cos or mod runs on a per-rotation array (only on the limits' own numbers), which on XLA's
    # CPU backend cost ~20 ns per float32 element each
    lim = jl.EulerBox.from_degrees([-60, -40, -70], [60, 40, 70], "zyx")
    q = jnp.asarray(random_quats(64, seed=9), jnp.float32)
    slow = {"atan2", "sin", "cos", "rem", "tan", "asin", "acos"}
    for f in (lambda x: lim.clamp(x), lambda x: jax.grad(lambda y: jnp.sum(lim.clamp(y) ** 3))(x)):
        jx = jax.make_jaxpr(f)(q)
        per_rotation = [e.primitive.name for e in eqns(jx) if e.primitive.name in slow
                        and any(64 in getattr(v.aval, "shape", ()) for v in e.outvars)]
        assert per_rotation == []
        assert any(e.primitive.name in ("sin", "cos") for e in eqns(jx))  # the limits' own


def _over_the_rim(n, radii, seed):
    """Quaternions whose vector lies over the flat face of a flat ellipsoid next to its rim (the
    projection's slow case, see experiments.problems.flat_set): the small axis (x) 1–10^4 of
    its radius (capped inside the unit ball), the others a rim point scaled by 1 ± 1e-6..1e-1."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 2))
    e = d / np.sqrt(np.sum((d / radii[1:]) ** 2, 1, keepdims=True))
    e *= 1 + rng.choice([-1, 1], (n, 1)) * 10 ** rng.uniform(-6, -1, (n, 1))
    room = np.sqrt(np.maximum(0.995 - np.sum(e * e, 1), 0))
    x = np.minimum(radii[0] * 10 ** rng.uniform(0, 4, n), room) * rng.choice([-1, 1], n)
    v = np.concatenate([x[:, None], e], 1)
    return np.concatenate([np.sqrt(1 - np.sum(v * v, 1, keepdims=True)), v], 1)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("small", [2e-3, 1e-6, 1e-9])
def test_flat_limits(small, dtype):
    """One angle tiny against the others (radius ratios 1e-3 to 1e-9): values and gradients
    finite at the rotations and at their clamps, clamps admissible and idempotent, and down to
    ratio 1e-3 (the projection's contract, see jaxlimits/_projection.py) the closest point,
    against a float64 bisection."""
    angles = np.array([small, 1.2, 2.0])
    radii = np.sin(np.asarray(angles, dtype) / 2).astype(np.float64)
    q = np.concatenate([random_quats(700, seed=7), _over_the_rim(800, radii, seed=8), singular_quats()])
    q = np.asarray(q, dtype)
    swings = [jl.SwingTwist((-0.5, 0.8), (small, 1.5), space=s) for s in ("qvec", "expmap", "mrp")]
    for kind, lim in zip(["ellipsoid", "swing-qvec", "swing-expmap", "swing-mrp"], [jl.Ellipsoid(angles)] + swings):
        c, _, _, *g = forward_and_grad(lim, q)
        assert np.all(np.isfinite(c)) and _finite(g), kind
        cc, vc, contained, *gc = forward_and_grad(lim, c)
        tol = _qvec_tol(kind, c, dtype)
        assert np.all(vc <= tol), (kind, vc.max(), np.sum(vc > tol))
        assert bool(contained.all()) and _finite(gc), kind
        assert np.all(quat_close_up_to_sign(cc, c) <= tol), kind
    # the Ellipsoid's clamp is the projection of q's canonical vector part
    if radii.min() >= 1e-3 * radii.max():
        q64 = np.asarray(q, np.float64)
        q64 /= np.linalg.norm(q64, axis=1, keepdims=True)
        ref = project_bisection(q64[:, 1:] * np.where(q64[:, :1] < 0, -1, 1), radii)
        c = np.asarray(forward_and_grad(jl.Ellipsoid(angles), q)[0], np.float64)
        got = c[:, 1:] * np.where(c[:, :1] < 0, -1, 1)
        err = np.abs(got - ref).max(1)
        at_pi = np.abs(q64[:, 0]) < 1e-6  # q and -q both canonical to rounding: either sign
        err[at_pi] = np.minimum(err[at_pi], np.abs(got + ref).max(1)[at_pi])
        err /= radii.max()
        assert err.max() <= (2e-6 if dtype == np.float32 else 1e-12), err.max()
