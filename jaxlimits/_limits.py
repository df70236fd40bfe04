"""Joint-limit types: Hinge, EulerBox, SwingTwist, EllipticCylinder, Ellipsoid, ConvexHull, SwingHull.

Every limit is an immutable ``equinox.Module``: its numbers are arrays (differentiable, so limits
can be learned; leading batch axes give one limit per joint, and q's batch broadcasts with them:
limits of batch ``(J,)`` clamp q ``(frames, J, 4)``), its configuration (axis, space, order,
sequence) is static. The uniform interface:

- ``clamp(q) -> q'``: ``(..., 4)`` in and out, canonical (w >= 0). Non-unit input is normalized
  first; a zero or non-finite quaternion gives NaN (no error, no hang), and so does one with
  max|q_i| outside [3.1e-16, 2.3e18] in float32 ([1.0e-146, 1.7e153] in float64), see
  :func:`_in_range` (``quat_normalize`` first takes any finite scale). The result is the
  admissible rotation closest to q *in the limit's parameter space*; admissible rotations come
  back unchanged (up to sign).
- ``violation(q) -> (...)``: rotation angle (radians) between q and ``clamp(q)``; 0 inside.
- ``contains(q, atol=None) -> bool (...)``: ``violation(q) <= atol`` (default ``16·sqrt(eps)``).

Each pipeline reads: quaternion -> canonical -> (swing, twist) or qvec -> projection -> recompose.

Jitting: ``jax.jit(limit.clamp)`` works (the limit is hashed by identity, its numbers become
compile-time constants, so a new limit object recompiles). To reuse one compiled function
across limits or to differentiate w.r.t. the limit, pass it as an argument:
``jax.jit(lambda lim, q: lim.clamp(q))(limit, q)`` or ``eqx.filter_jit``.
Called eagerly (no tracer among the arguments), ``clamp`` / ``violation`` / ``contains`` run
through one cached ``jax.jit`` (see ``_jit_when_eager``); traced, they are inlined.
"""

from __future__ import annotations

import contextlib
import functools
import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Bool, Float

from ._gjk import Polytope, _chunked_whole_derivative, _columns, _stopping_query, project_convex
from ._maps import (
    _euler_half_vectors,
    _euler_layout,
    _euler_quat,
    _euler_quat_tangent,
    _euler_tangent,
    _expmap_scale_unit,
    _expmap_ws,
    _parse_seq,
    _qvec_w_moved,
)
from ._projection import (
    _project_parts,
    default_steps,
    given_multipliers,
    multipliers_given,
    project_ellipsoid,
    recorded_multipliers,
)
from ._quaternion import (
    _check_batches,
    _eps,
    _jit_when_eager,
    _lead_sign,
    _limit_constant,
    _mul_sparse,
    _quat,
    _rsqrt,
    _safe_sqrt,
    _shared,
    _sign_where,
    _stacked,
    _stored,
    _sum_last,
    quat_angle,
    quat_canonical,
    quat_conj,
    quat_mul,
    quat_normalize,
)
from ._swing_twist import (
    _NAMED,
    _clamp_half_angle,
    _comp,
    _decompose,
    _swing_parts,
    _twist_parts,
    _twist_quat,
    clamp_half_angle,
)

__all__ = ["Hinge", "EulerBox", "SwingTwist", "EllipticCylinder", "Ellipsoid", "ConvexHull", "SwingHull", "JointLimit"]

PI = math.pi


# ----------------------------------------------------------------------------- validation


def _concrete(x) -> np.ndarray | None:
    """The value as NumPy if it is concrete (not a tracer), else None (checks are skipped)."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        return None


def _deg2rad(x):
    """Degrees to radians, leaf by leaf of ``x`` (a number, an array or a pair of them): NumPy
    for concrete values (in float64, rounded once where the limit stores them), ``jnp`` for
    traced ones (a limit built inside jit / grad from numbers in degrees, as a learned one is;
    NumPy's conversion had raised a TracerArrayConversionError there)."""
    return jax.tree_util.tree_map(lambda a: jnp.deg2rad(a) if isinstance(a, jax.core.Tracer) else np.deg2rad(a), x)


def _check_range(name: str, value, lo: float, hi: float, *, open_lo: bool = False) -> None:
    """ValueError unless ``lo <= value <= hi`` (``lo < value`` with ``open_lo``), the bounds
    taken with a rounding margin of ``value``'s dtype: float32 π is 3.1415927 > π, and a limit
    of ±π (or π/2) written in float32, as JAX does by default, must pass."""
    v = _concrete(value)
    if v is None:
        return
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    dtype = getattr(value, "dtype", np.float64)
    eps = float(np.finfo(dtype).eps) if np.issubdtype(dtype, np.floating) else 0.0
    lo_, hi_ = lo - 2 * eps * abs(lo), hi + 2 * eps * abs(hi)
    bad = (v <= lo if open_lo else v < lo_) | (v > hi_)
    if np.any(bad):
        lb = "(" if open_lo else "["
        raise ValueError(f"{name} must lie in {lb}{lo:.6g}, {hi:.6g}] radians, got {value!r}")


def _check_order(name_lo: str, lo, name_hi: str, hi) -> None:
    a, b = _concrete(lo), _concrete(hi)
    if a is not None and b is not None and np.any(a > b):
        raise ValueError(f"{name_lo} must be <= {name_hi}, got {lo!r} > {hi!r}")


def _as_array(x, name: str, trailing: tuple[int, ...] = ()) -> Array:
    try:
        a = jnp.asarray(x)
    except TypeError as e:
        raise ValueError(f"{name} must be numbers, got {x!r}") from e
    if jnp.issubdtype(a.dtype, jnp.complexfloating):
        raise ValueError(f"{name} must be real numbers, got dtype {a.dtype}")
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.result_type(float))
    if getattr(a, "weak_type", False):  # Python floats: a strong dtype, so one compile serves all
        a = jax.lax.convert_element_type(a, a.dtype)
    if trailing and a.shape[a.ndim - len(trailing):] != trailing:
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, trailing))}), got {a.shape}")
    return a


def _interval(x, name: str) -> tuple[Array, Array]:
    """A (lo, hi) pair given as a 2-sequence or an array (..., 2)."""
    if isinstance(x, (tuple, list)):
        if len(x) != 2:
            raise ValueError(f"{name} must be a pair (lower, upper), got {x!r}")
        return _as_array(x[0], f"{name}[0]"), _as_array(x[1], f"{name}[1]")
    a = _as_array(x, name, (2,))
    return a[..., 0], a[..., 1]


def _swing_radii(x, name: str) -> Array:
    """Swing limits as an array (..., 2, 2): [axis][negative side, positive side].

    Accepts (a1, a2) with scalars (symmetric) or pairs (negative, positive), or arrays of shape
    (..., 2) (symmetric) / (..., 2, 2).
    """
    if isinstance(x, (tuple, list)):
        if len(x) != 2:
            raise ValueError(f"{name} must have two entries (about each swing axis), got {x!r}")
        parts = []
        for i, a in enumerate(x):
            if isinstance(a, (tuple, list)):
                if len(a) != 2:
                    raise ValueError(f"{name}[{i}] must be a scalar or a pair (negative, positive), got {a!r}")
                parts.append(jnp.stack(jnp.broadcast_arrays(*[_as_array(v, name) for v in a]), -1))
            else:
                s = _as_array(a, name)
                parts.append(jnp.stack([s, s], -1))
        return jnp.stack(jnp.broadcast_arrays(*parts), -2)
    a = _as_array(x, name)
    if a.ndim >= 2 and a.shape[-2:] == (2, 2):
        return a
    if a.ndim >= 1 and a.shape[-1] == 2:
        return jnp.stack([a, a], -1)
    raise ValueError(f"{name} must have shape (..., 2) or (..., 2, 2), got {a.shape}")


def _twist_param(twist) -> Array:
    """Validated ``twist (..., 2)`` in [-π, π] with lo <= hi."""
    lo, hi = _interval(twist, "twist")
    _check_range("twist", lo, -PI, PI)
    _check_range("twist", hi, -PI, PI)
    _check_order("twist[0]", lo, "twist[1]", hi)
    return jnp.stack(jnp.broadcast_arrays(lo, hi), -1)


def _twist_swing_params(twist, swing) -> tuple[Array, Array]:
    """Validated ``twist (..., 2)`` in [-π, π] with lo <= hi, and ``swing (..., 2, 2)`` in (0, π]."""
    swing_r = _swing_radii(swing, "swing")
    _check_range("swing", swing_r, 0.0, PI, open_lo=True)
    return _twist_param(twist), swing_r


def _check_unit_frame(frame) -> Array | None:
    if frame is None:
        return None
    frame = _as_array(frame, "frame", (4,))
    f = _concrete(frame)
    if f is not None and (not np.all(np.isfinite(f)) or np.any(np.abs(np.linalg.norm(f, axis=-1) - 1) > 1e-6)):
        raise ValueError(f"frame must be a unit quaternion (w, x, y, z), got {frame!r}")
    return frame


def _check_space_order(space: str, order: str) -> None:
    if space not in _SPACE_RADIUS:
        raise ValueError(f"space must be 'qvec', 'expmap' or 'mrp', got {space!r}")
    if order not in ("swing_twist", "twist_swing"):
        raise ValueError(f"order must be 'swing_twist' or 'twist_swing', got {order!r}")


def _axis_index(twist_axis) -> int:
    if isinstance(twist_axis, str) and twist_axis.lower() in _NAMED:
        return _NAMED[twist_axis.lower()]
    raise ValueError(f"twist_axis must be 'x', 'y' or 'z' (use frame= for other axes), got {twist_axis!r}")


# ----------------------------------------------------------------------------- shared pieces


def _prepare(q: ArrayLike) -> Array:
    return _canonical_unit(_quat(q))


def _in_range(c: list) -> Array:
    """Where the clamps normalize q (components ``c``) exactly: ``m = max|c_i|`` at least
    sqrt(smallest normal / eps) (below it the squares of q's smaller components flush to zero
    and the normalized q is not unit: float32 clamps were off by 5e-6 at |q| = 2^-55 and by up
    to 0.5 at 2^-62) and at most sqrt(largest finite / 16) / 2 (headroom for |q|² and the Hinge
    and EulerBox tangents' sums of squares, which overflowed to NaN gradients from |q| ~ 1e19).
    float32: 3.1e-16 <= m <= 2.3e18; float64: 1.0e-146 <= m <= 1.7e153. Outside, the clamp is
    NaN, as for a zero q. Decided on m, which is exact, not on |q|², which XLA rounds
    differently in the fusions that read it: near a threshold on |q|² some output components
    saw the row valid and others not (NaN in three components of the normalized q, a clamp of
    4e18). q is not rescaled instead (twice the float32 qvec clamp's time, see
    ``_range_scale``); this test costs no measurable time (10^6 float32 rotations, 4
    alternating rounds, clamp ns per rotation, n2 > 0 & finite -> this: SwingTwist qvec
    23.2–37.0 -> 21.8–26.5, mrp 23.7–37.6 -> 23.8–27.7, Hinge 5.1–8.2 -> 4.6–7.2)."""
    f = jnp.finfo(c[0].dtype)
    m = functools.reduce(jnp.maximum, [jnp.abs(ci) for ci in c])
    return (m >= math.sqrt(float(f.smallest_normal) / float(f.eps))) & (m <= math.sqrt(float(f.max) / 16) / 2)


@jax.custom_jvp
def _canonical_unit(q: Array) -> Array:
    """``quat_canonical(quat_normalize(q))`` (NaN for a zero or non-finite q), with its tangent
    written per component.

    One scale ``s / |q|`` per rotation, behind :func:`_shared`: as ``q / sqrt(Σ q²)`` XLA's CPU
    backend materialized ``q * q`` and the reduction as two arrays, each read again, and ran the
    divide as a (scalar) rsqrt call: three loop fusions, now one (10^6 float32 rotations, A/B:
    5.3–7.3 -> 2.8 ns per rotation; the floor is 0.7–1.3).
    """
    c = [q[..., i] for i in range(4)]
    n2 = sum(ci * ci for ci in c)
    ok = _in_range(c)
    k = jnp.where(ok, _shared(_rsqrt(jnp.where(ok, n2, 1))), jnp.nan)
    ks = k * _lead_sign(q)
    # |w|·k rather than w·ks: w >= 0 exactly, whatever rounding XLA gives each copy of w
    return jnp.stack([jnp.abs(c[0]) * k] + [ci * ks for ci in c[1:]], axis=-1)


@_canonical_unit.defjvp
def _canonical_unit_jvp(primals, tangents):
    # out = s q / |q| (s = ±1, piecewise constant): d out = (s / |q|) (dq − out (out · dq)),
    # 0 where q is zero or not finite (out NaN). Per component, with no (..., 1) -> (..., 4)
    # broadcasts: their transposes are reductions, which XLA's CPU backend does not fuse.
    (q,), (dq,) = primals, tangents
    out = _canonical_unit(q)
    # the primal's sum of squares, in the same order and per component (as _sum_last(q * q),
    # XLA stored the (..., 4) squares as an array: 6.8 ms of a 97 ms SwingTwist VJP at 10^6)
    n2 = sum(q[..., i] * q[..., i] for i in range(4))
    ok = _in_range([q[..., i] for i in range(4)])
    k = _shared(_rsqrt(jnp.where(ok, n2, 1)))
    k = jnp.where(_lead_sign(q) < 0, -k, k)
    c = [jnp.where(ok, out[..., i], 0) for i in range(4)]
    # One unstack, not four slices: reverse mode makes it one stack, where each slice became a
    # zero-padded (..., 4) array and an add (Hinge clamp+VJP 40 -> 31 ns, A/B).
    d = list(jnp.unstack(dq, axis=-1))
    dot = sum(ci * di for ci, di in zip(c, d))
    # where, not a factor 0: its transpose also stops NaN cotangents from the NaN output rows
    return out, jnp.stack([jnp.where(ok, k * (di - ci * dot), 0) for ci, di in zip(c, d)], -1)


@jax.custom_jvp
def _stored_tangent(x: Array) -> Array:
    """Identity whose tangent (in reverse mode: cotangent) is :func:`_stored`."""
    return x


@_stored_tangent.defjvp
def _stored_tangent_jvp(primals, tangents):
    return primals[0], _stored(tangents[0], primals[0])


def _canonical_output(qn: Array, out: Array) -> Array:
    """``_nan_where_invalid(qn, quat_canonical(out))`` for an ``out`` XLA has stored (a loop's
    or :func:`_materialized`'s result), as one product with a per-rotation factor: NaN where
    ``qn`` is NaN, else the canonical sign of the stored row (so s·w = |w|, the sign read from
    the same copy of w; at w = 0 exactly, -0.0 may appear).

    XLA's CPU backend emits quat_canonical's stack of components, and the select after it,
    element by element; this is one elementwise pass. A/B at 262144 rotations, float32 clamp:
    SwingTwist qvec 22.1 -> 20.2 ns, EllipticCylinder 69.7 -> 64.8; outputs equal. (Written
    this way inside quat_canonical itself, Hinge went 6.5 -> 38.6 ns; a where that kept w at
    +0.0 added ~28 estimated flops to the VJP of one rotation, see experiments.bench.)
    """
    s = jnp.where(jnp.isnan(qn[..., 0]), jnp.nan, _lead_sign(out))
    return out * s[..., None]


def _nan_where_invalid(qn: Array, out: Array) -> Array:
    """NaN where the normalized input is NaN (zero or non-finite quaternion)."""
    return jnp.where(jnp.isnan(qn[..., :1]), jnp.nan, out)


def _project_quadrants(point: Array, radii22: Array) -> Array:
    """Closest point of the convex set made of four quarter-ellipses (radii per half-axis).

    For a point in one quadrant the closest point is that quadrant's ellipse's, since the
    neighbouring quarters lie on the inner side of its tangent there (the pieces meet with
    matching tangents on the axes). ``radii22 (..., 2, 2)``: [axis][negative, positive].
    """
    p = [point[..., i] for i in range(2)]
    r = [jnp.where(pi >= 0, radii22[..., i, 1], radii22[..., i, 0]) for i, pi in enumerate(p)]
    c, _ = _project_parts(p, r, None, default_steps(2, point.dtype))
    return jnp.stack(c, axis=-1)


def _swing_to_space(s: Array, jk: tuple[int, int], space: str) -> Array:
    """Swing quaternion (its twist-axis component is 0; an ``(..., 4)`` array or a tuple of its
    components) -> 2D point in the swing space."""
    w, a, b = _comp(s, 0), _comp(s, 1 + jk[0]), _comp(s, 1 + jk[1])
    if space == "qvec":
        return jnp.stack([a, b], -1)
    if space == "mrp":  # v / (1 + w), w >= 0: one reciprocal for both components
        k = _shared(1 / (1 + w))
    else:
        # expmap: 2·atan2(|v|, w)/|v| · v (series near 0) from the unit swing's components, not
        # through a (..., 4) quaternion and _expmap_scale (XLA's flop estimate of a one-rotation
        # clamp 706 -> 537, VJP 1231 -> 960 with _expmap_scale_unit's derivatives)
        k = _expmap_scale_unit(w, a * a + b * b)
    return jnp.stack([a * k, b * k], -1)


def _space_to_swing(u: Array, axis: int, jk: tuple[int, int], space: str, s: tuple) -> list:
    """2D swing-space point ``(..., 2)`` -> swing quaternion as 4 components, ``None`` (a
    structural zero) for the twist-axis one, for ``_mul_sparse``. ``s``: the swing's 4
    components before the clamp (qvec: w from them by :func:`_qvec_w_moved`)."""
    u0, u1 = u[..., 0], u[..., 1]
    if space == "qvec":
        w, c0, c1 = _qvec_w_moved(s[0], (s[1 + jk[0]], s[1 + jk[1]]), (u0, u1)), u0, u1
    elif space == "mrp":
        n2 = u0 * u0 + u1 * u1
        k = _shared(1 / (1 + n2))
        w, c0, c1 = (1 - n2) * k, 2 * u0 * k, 2 * u1 * k
    else:
        w, k = _expmap_ws(u0 * u0 + u1 * u1)
        c0, c1 = k * u0, k * u1
    out = [w, None, None, None]
    out[1 + jk[0]], out[1 + jk[1]] = c0, c1
    return out


_SPACE_RADIUS = {
    "qvec": lambda a: _limit_constant(jnp.sin(a / 2)),
    "expmap": lambda a: a,
    "mrp": lambda a: _limit_constant(jnp.tan(a / 4)),
}


class JointLimit(eqx.Module):
    """Base class: ``clamp``, ``violation`` and ``contains`` from one ``_clamp`` per type."""

    # Identity hash, so that ``jax.jit(limit.clamp)`` works (see the module docstring).
    __hash__ = object.__hash__

    # The array fields that may carry batch axes (one limit per joint), each with the number of
    # its trailing axes that are one limit's (``twist (..., 2)``: 1); see ``_batched``.
    _event_ndims: ClassVar[dict[str, int]] = {}
    # whether ``_batched`` merges frames into a short joint axis (where measured faster)
    _regroup: ClassVar[bool] = True
    # whether a large batch's tangent runs in pieces (see ``_tangent_in_pieces``; where measured faster)
    _tangent_pieces: ClassVar[bool] = False
    # whether those pieces reuse the value's Newton multipliers (see ``_piecewise_tangent_jvp``):
    # only where every projection of ``_clamp`` is traced at its top level (no loop around it)
    _given_multipliers: ClassVar[bool] = False

    def _clamp(self, q: Array) -> Array:  # canonical unit q (..., 4) -> admissible (..., 4)
        raise NotImplementedError

    def _clamp_out(self, q: Array) -> Array:  # clamp of a (..., 4) q, any norm and sign
        qn = _prepare(q)
        return _canonical_output(qn, self._clamp(qn))

    def _violation(self, q: Array) -> Array:
        return _violation_of(_prepare(q), self._clamp)

    @_jit_when_eager()
    def clamp(self, q: ArrayLike) -> Float[Array, "*batch 4"]:
        """The admissible rotation closest to q in this limit's space; ``(..., 4)`` canonical.

        q's batch axes broadcast with the limit's (a limit per joint ``(J,)`` against q
        ``(frames, J, 4)``); the result has the broadcast batch shape.

        Outside the limit its derivative keeps only the directions along the boundary, so an
        optimizer over q through the clamp alone can stop outside, where going back in would
        help: add ``violation(q)`` to the loss (README, "A limit inside an optimizer";
        ``experiments.optimize``)."""
        return _batched(self, type(self)._clamp_out, _quat(q), 1)

    @_jit_when_eager()
    def violation(self, q: ArrayLike) -> Float[Array, "*batch"]:
        """Rotation angle (radians) between q and ``clamp(q)``; 0 inside; finite gradients."""
        return _batched(self, type(self)._violation, _quat(q), 0)

    @_jit_when_eager()
    def contains(self, q: ArrayLike, atol: float | None = None) -> Bool[Array, "*batch"]:
        """``violation(q) <= atol`` (radians, may broadcast).

        Default ``16·sqrt(eps)`` (float32: 5.5e-3 rad, float64: 2.4e-7 rad): the limits that
        clamp a quaternion vector rebuild the clamped rotation's w from it, which near angle π
        is resolved only to about sqrt(eps) where the clamp moved the point (a boundary at or
        next to π; admissible rotations come back unchanged, see ``_qvec_w_moved``), so
        ``contains(clamp(q))`` holds everywhere with this default.
        """
        v = self.violation(q)
        if atol is None:
            return v <= 16 * math.sqrt(_eps(v.dtype))
        _check_batches(("q", v, 0), ("atol", atol, 0))
        return v <= atol


def _violation_of(qn: Array, clamp) -> Array:
    """The violation: the angle between canonical unit ``qn`` and its clamp ``clamp(qn)``
    (either sign), NaN where qn is."""
    v = quat_angle(quat_mul(quat_conj(qn), clamp(qn)))
    return jnp.where(jnp.isnan(qn[..., 0]), jnp.nan, v)


# Along a minor batch axis shorter than this XLA's CPU loops ran slowly (see _batched).
_MINOR_MIN = 16


def _batch_layout(b: tuple[int, ...], p: tuple[int, ...], regroup: bool = True):
    """The layout ``_batched`` gives a batch ``b`` (q's and the limit's broadcast) where the
    limit's numbers have batch shape ``p``: ``None`` (as it is), or ``(form, lead, k)``: ``b``
    merged (a reshape, its order kept) into ``lead``, ``"flat"`` (one axis), ``"vr"`` (the
    limit's axes, then those it is broadcast along) or ``"rv"`` (the reverse, the limit's
    numbers repeated ``k`` times along the minor axis; ``k = 1`` unless ``regroup``)."""
    n = len(b)
    if n <= 1 or math.prod(b) == 0:
        return None
    p = (1,) * (n - len(p)) + tuple(p)
    v_axes = [d for d in range(n) if b[d] > 1 and p[d] > 1]
    r_axes = [d for d in range(n) if b[d] > 1 and p[d] == 1]
    nv, nr = math.prod(b[d] for d in v_axes), math.prod(b[d] for d in r_axes)
    if not v_axes or not r_axes:
        return "flat", (nv * nr,), 1
    if max(v_axes) < min(r_axes):
        return "vr", (nv, nr), 1
    if max(r_axes) < min(v_axes):
        k0 = -(-_MINOR_MIN // nv)  # the fewest repeats that make the minor axis long enough
        k = next((k for k in range(k0, 4 * k0 + 1) if nr % k == 0), 1) if regroup and nv < _MINOR_MIN else 1
        return "rv", (nr // k, k * nv), k
    return None  # interleaved


def _batched(limit: JointLimit, fn, q: Array, out_ndim: int) -> Array:
    """``fn(limit, q)`` (``(..., 4)`` -> ``(...)`` + ``out_ndim`` trailing axes) with the batch,
    q's leading axes broadcast with the limit's, reshaped to at most two axes for XLA.

    XLA's CPU backend emits a fusion as loops over its array's axes, vectorized along the minor
    one; with a short minor axis (q ``(frames, J, 4)``, J = 4 or 8) most of the work ran in
    short loops. SwingTwist qvec float32 clamp of 10^6 rotations, ns per rotation: one limit,
    26 as ``(10^6, 4)``, 92–110 as ``(250000, 4, 4)``; one limit per joint, J = 4: 103–123.
    The axes along which the limit's numbers vary (V, the joints) and those along which they
    are broadcast (R, the frames) are each merged into one, axes of size 1 dropped (reshapes,
    free): one group is one flat axis; for ``(R, V)`` with V < ``_MINOR_MIN``, k consecutive
    frames are merged into the minor axis, ``(R/k, k·V)``, and the limit's numbers repeated
    k times (computed on the small array; k the first divisor of R from ``ceil(16/V)`` to 4
    times that, else none). A/B in one process, 10^6 float32, J = 4, clamp / clamp+VJP (q) ns
    per rotation, as it was -> this: SwingTwist qvec 104–123 / 130–146 -> 50–54 / 126–130,
    Ellipsoid 97–117 / 181–231 -> 71–78 / 173–196, SwingHull 238 / 391 -> 188 / 387, Hinge
    23 / 29 -> 28 / 17–19 (the sum lower). EulerBox (108–125 / 231–252 -> 118–131 / 252–274)
    and EllipticCylinder (148–167 / 415–489 -> 166–197 / 430–495) were slower this way, so
    they keep the frames apart (``_regroup = False``); transposing q to ``(V, R)`` made those
    two slower still (+30–45 ns). ``(V, R)`` and interleaved axes keep their order. Each
    rotation's computation is the same in every layout. Where the limit's numbers do not vary
    along the leading axis, a large batch's tangent runs in pieces along it
    (:func:`_tangent_in_pieces`).
    """
    ev = limit._event_ndims
    arrs = {k: a for k in ev if (a := getattr(limit, k)) is not None}
    batch_of = {k: a.shape[: a.ndim - ev[k]] for k, a in arrs.items()}
    try:
        p = jnp.broadcast_shapes(*batch_of.values()) if arrs else ()
    except ValueError as e:
        raise ValueError(f"{type(limit).__name__}: the batch shapes of its numbers do not broadcast: "
                         + ", ".join(f"{k} {b}" for k, b in batch_of.items())) from e
    try:
        b = jnp.broadcast_shapes(q.shape[:-1], p)
    except ValueError as e:
        raise ValueError(f"q must have shape (..., 4) with a batch shape that broadcasts with the "
                         f"limit's {p}, got {q.shape}") from e
    layout = _batch_layout(b, p, limit._regroup)
    if layout is None:
        # one axis, or none, or interleaved axes: as it is (in pieces along a single axis when
        # the limit is the same for every rotation)
        return _tangent_in_pieces(fn, limit, q) if len(b) == 1 and math.prod(p) == 1 else fn(limit, q)
    form, lead, k = layout
    p = (1,) * (len(b) - len(p)) + tuple(p)
    nv = math.prod(p)
    fields = {}
    for name, a in arrs.items():
        e = a.shape[a.ndim - ev[name]:]
        if math.prod(batch_of[name]) == 1:  # one limit for all: no batch axes
            fields[name] = a.reshape(e)
            continue
        a = jnp.broadcast_to(a, p + e).reshape((nv,) + e)
        if k > 1:
            a = jnp.tile(a, (k,) + (1,) * len(e))
        fields[name] = a.reshape((nv, 1) + e) if form == "vr" else a
    if fields:
        limit = eqx.tree_at(lambda m: [getattr(m, k) for k in fields], limit, list(fields.values()))
    q = jnp.broadcast_to(q, b + (4,)).reshape(lead + (4,))
    # pieces along the leading axis where the limit's numbers do not vary along it: one limit
    # ("flat", nv = 1) or one per joint along the minor axis ("rv")
    out = _tangent_in_pieces(fn, limit, q) if form == "rv" or nv == 1 else fn(limit, q)
    return out.reshape(b + out.shape[out.ndim - out_ndim:])


# Rotations per piece of a large batch's tangent (see _tangent_in_pieces); 0: never in pieces.
_PIECE = 65536


def _pieces(rows: int, per: int) -> int:
    """Into how many pieces :func:`_tangent_in_pieces` splits ``rows`` rows of ``per``
    rotations: the fewest m from ``ceil(rows·per / _PIECE)`` up to 4 times that that divide the
    rows evenly into pieces of a multiple of 4 rotations (so that each piece of a float32
    ``(..., 4)`` array starts 64-byte aligned); 1 (no pieces) for fewer than ``2·_PIECE``
    rotations or where there is no such m. A padded last piece, copied in, measured as slow as
    no pieces (its copies are full-size temporaries)."""
    n = rows * per
    if not _PIECE or n < 2 * _PIECE:
        return 1
    m0 = -(-n // _PIECE)
    return next((m for m in range(m0, min(4 * m0, rows) + 1) if rows % m == 0 and rows // m * per % 4 == 0), 1)


def _tangent_in_pieces(fn, limit: JointLimit, q: Array) -> Array:
    """``fn(limit, q)`` for ``q (rows, ..., 4)`` whose limit's numbers do not vary along the
    rows, with its tangent (in reverse mode: its cotangent) computed in pieces of rows
    (``lax.map``), each piece recomputing its own forward values (``jax.checkpoint``); the
    value itself is computed on the whole batch as before.

    Why: a differentiated clamp's temporaries are one XLA allocation of ~115 bytes per rotation
    in float32 (SwingTwist qvec, 10^6 rotations: 115 MB), above glibc's largest mmap threshold
    (32 MB), so every call maps it afresh and faults in (the kernel zeroing) every page. One
    piece's (~7-10 MB at 65536 rotations) is reused from the heap and stays in the caches; the
    loop holds no residuals across pieces (only q, which is the input). In-process A/B, 10^6
    float32 rotations, cotangent of q, ns per rotation, whole -> pieces: SwingTwist qvec 93.7 ->
    45.4, mrp 136.4 -> 50.4, expmap 125.4 -> 77.0, EllipticCylinder 401.6 -> 176.1 (value and
    gradient 121.8 -> 66.1 ... 388 -> 332; with the value returned as well, whose whole-batch
    computation keeps its 30.5 MB, mrp 142 -> 82). Forward mode pays a recompute of each piece's
    forward values: EllipticCylinder 230 -> 322. Hinge (6 -> 38), EulerBox (199 -> 274; with its
    trig-free clamp 104–112 -> 151–196) and Ellipsoid (122 -> 135) were slower in pieces and
    stay whole (``_tangent_pieces``), and the hulls run GJK in chunks of their own (the other
    way round). SwingTwist's pieces take the Newton multipliers t* of the value's projection
    (``_given_multipliers``; recorded while the value is traced,
    :func:`~jaxlimits._projection.recorded_multipliers`), so their recomputed forward
    values skip the Newton loop: the same t*, so the same values and gradients (bit for bit in
    the A/B in PERFORMANCE.md; to rounding where the stored swing moves XLA's fusions: 1.8e-7
    relative in float32 with a frame and the limit's gradients). EllipticCylinder's projections
    run inside its loop over the antipodes, where a recorded t* would be the loop body's tracer:
    it solves. CPU only: on a GPU the allocator pools its buffers and one piece would not fill
    the device. experiments/PERFORMANCE.md: "Gradients of large batches"."""
    m = _pieces(q.shape[0], math.prod(q.shape[1:-1])) if limit._tangent_pieces else 1
    if m == 1 or jax.default_backend() != "cpu":
        return fn(limit, q)
    return _piecewise_tangent(fn, m, limit, q)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _piecewise_tangent(fn, m: int, limit: JointLimit, q: Array) -> Array:
    return fn(limit, q)


@functools.partial(_piecewise_tangent.defjvp, symbolic_zeros=True)
def _piecewise_tangent_jvp(fn, m, primals, tangents):
    limit, q = primals
    dlimit, dq = tangents
    leaves, tdef = jax.tree_util.tree_flatten(limit)
    dleaves = jax.tree_util.tree_leaves(dlimit, is_leaf=_is_zero)
    live = [i for i, t in enumerate(dleaves) if not _is_zero(t)]  # the limit's numbers with tangents
    q_live = not _is_zero(dq)
    # The value's Newton multipliers, recorded while it is traced, go to the pieces, which then
    # take no Newton step (where the limit allows it: _given_multipliers; a t* that does not
    # have the batch's rows, none expected, leaves the pieces to solve)
    with recorded_multipliers() if limit._given_multipliers else contextlib.nullcontext([]) as ts:
        out = fn(limit, q)
    if not live and not q_live:
        return out, jnp.zeros_like(out)
    if any(t.shape[:1] != q.shape[:1] for t in ts):
        ts = []

    def piece(xs):  # one piece's tangent, along the arguments that have one (dx: None if q's is zero)
        x, dx, tx = xs

        def f(*args):
            ls = list(leaves)
            for i, a in zip(live, args[q_live:]):
                ls[i] = a
            return fn(jax.tree_util.tree_unflatten(tdef, ls), args[0] if q_live else x)

        primals = ([x] if q_live else []) + [leaves[i] for i in live]
        tangents = ([dx] if q_live else []) + [dleaves[i] for i in live]
        with given_multipliers(tx):
            return jax.jvp(f, primals, tangents)[1]

    split = lambda a: a.reshape((m, a.shape[0] // m) + a.shape[1:])  # noqa: E731
    d = jax.lax.map(jax.checkpoint(piece), (split(q), split(dq) if q_live else None, [split(t) for t in ts]))
    return out, d.reshape(q.shape[:1] + d.shape[2:])


# ----------------------------------------------------------------------------- Hinge


class Hinge(JointLimit):
    """1-DoF joint: keeps only the rotation about ``axis`` and clamps its angle.

    Args:
        lower, upper: angle limits (radians), ``-π <= lower <= upper <= π``; arrays broadcast
            (one hinge per joint).
        axis: ``"x"``, ``"y"`` or ``"z"`` (static).

    ``clamp(q)``: twist of q about the axis (swing-twist decomposition), its angle in [-π, π]
    clamped as :func:`clamp_angle` does (nearest limit by angle; computed by
    :func:`clamp_half_angle` on the half-angle vector). At the 180° swing singularity the
    twist is undefined and taken as the identity.
    """

    lower: Array
    upper: Array
    axis: str = eqx.field(static=True, default="x")
    _event_ndims: ClassVar[dict[str, int]] = {"lower": 0, "upper": 0}

    def __init__(self, lower, upper, axis: str = "x"):
        _axis_index(axis)
        self.lower, self.upper = _as_array(lower, "lower"), _as_array(upper, "upper")
        _check_range("lower", self.lower, -PI, PI)
        _check_range("upper", self.upper, -PI, PI)
        _check_order("lower", self.lower, "upper", self.upper)
        self.axis = axis.lower()

    @classmethod
    def from_degrees(cls, lower, upper, axis: str = "x") -> Hinge:
        return cls(_deg2rad(lower), _deg2rad(upper), axis)

    def _clamp(self, q):
        return _hinge_twist(q, self.lower.astype(q.dtype), self.upper.astype(q.dtype), _axis_index(self.axis))[0]

    def _clamp_out(self, q):
        return _hinge_clamp(q, self.lower.astype(q.dtype), self.upper.astype(q.dtype), _axis_index(self.axis))


def _hinge_twist(qn: Array, lower: Array, upper: Array, axis: int) -> tuple[Array, Array]:
    """The clamped twist of canonical unit ``qn`` (``Hinge._clamp``) and the mask where it is
    qn's own twist (not clamped to a limit, not on the 180° swing singular set)."""
    tw, tp, _, _, sing = _twist_parts(qn, axis)
    tw, tp, inside = _clamp_half_angle(tw, tp, lower, upper)
    return _twist_quat(tw, tp, axis), inside & ~sing


def _hinge_parts(q: Array, lower: Array, upper: Array, axis: int) -> tuple[Array, Array]:
    """``Hinge.clamp`` and the mask of the valid rotations whose twist it left unchanged."""
    qn = _prepare(q)
    twist, free = _hinge_twist(qn, lower, upper, axis)
    return _nan_where_invalid(qn, quat_canonical(twist)), free & ~jnp.isnan(qn[..., 0])


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _hinge_clamp(q: Array, lower: Array, upper: Array, axis: int) -> Array:
    """``Hinge.clamp`` with its derivative in q written out (the limits' through autodiff).

    Where the twist is unchanged the output is ``σ (q_0, q_a) / ρ`` on components 0 and 1 + a,
    ρ = |(q_0, q_a)| (the normalization of q cancels) and σ = ±1 the combined canonical
    signs, so ``d out = (σ / ρ) (I − v vᵀ) (dq_0, dq_a)``, v = (q_0, q_a) / ρ; elsewhere (the
    twist clamped to a limit, the singular set, invalid q) it is 0. Autodiff through the
    normalization, decomposition and canonical signs made the reverse pass ~6× the forward one
    (10^6 float32: 31 against 5 ns per rotation); this is one small fusion.
    """
    return _hinge_parts(q, lower, upper, axis)[0]


def _is_zero(t) -> bool:
    return type(t) is SymbolicZero


def _limits_jvp(f, lower, upper, dlo, dhi):
    """``f(lower, upper) -> (out, aux)`` and out's tangent along the limits' tangents (symbolic
    zeros allowed): ``(out, tan, aux)``, from one evaluation; f alone when both are zero."""
    if _is_zero(dlo) and _is_zero(dhi):
        out, aux = f(lower, upper)
        return out, jnp.zeros_like(out), aux
    dense = lambda x, t: jnp.zeros_like(x) if _is_zero(t) else t  # noqa: E731
    return jax.jvp(f, (lower, upper), (dense(lower, dlo), dense(upper, dhi)), has_aux=True)


@functools.partial(_hinge_clamp.defjvp, symbolic_zeros=True)
def _hinge_clamp_jvp(axis, primals, tangents):
    q, lower, upper = primals
    dq, dlo, dhi = tangents
    out, tan, free = _limits_jvp(lambda lo, hi: _hinge_parts(q, lo, hi, axis), lower, upper, dlo, dhi)
    if not _is_zero(dq):
        tan = tan + _hinge_q_tangent(q, dq, free, axis)
    return out, tan


def _hinge_q_tangent(q, dq, free, axis):
    # zeros outside the mask, so that no NaN of an invalid q meets a zero in the transpose
    q0, qa = jnp.where(free, q[..., 0], 1), jnp.where(free, q[..., 1 + axis], 0)
    inv = _shared(_rsqrt(q0 * q0 + qa * qa))
    v0, va = q0 * inv, qa * inv
    # σ: the input's canonical sign makes the twist's w >= 0, so the output's is +1, except at
    # w = 0, where both follow the first nonzero component (here q_a): σ = sign(q_0 or q_a).
    # (Not read off the output, which XLA would then compute a second time.)
    sig = jnp.where(jnp.where(q0 != 0, q0, qa) < 0, -inv, inv)
    d = jnp.unstack(dq, axis=-1)
    dot = v0 * d[0] + va * d[1 + axis]
    t0 = jnp.where(free, sig * (d[0] - v0 * dot), 0)
    cols = [jnp.zeros_like(t0)] * 4
    cols[0], cols[1 + axis] = t0, jnp.where(free, sig * (d[1 + axis] - va * dot), 0)
    return jnp.stack(cols, axis=-1)


# ----------------------------------------------------------------------------- Euler box


class EulerBox(JointLimit):
    """Independent limits on the three Euler angles of ``seq`` (SciPy conventions).

    Args:
        lower, upper: ``(..., 3)`` radians, in the order of ``seq``. The first and third angles
            in [-π, π] (clamped on the circle, nearest end by angle); the middle within its
            range, [-π/2, π/2] for Tait-Bryan sequences (``"XYZ"``), [0, π] for proper ones
            (``"ZXZ"``), where the Euler triple of a rotation is unique.
        seq: Euler sequence, static.

    ``clamp`` clamps each angle of q's Euler triple independently (the closest point of the box
    in Euler-angle space). Why this is unsuitable for shoulders and hips: near gimbal lock
    (middle angle at ±π/2, Tait-Bryan) the first and third angles rotate about nearly the same
    axis, so the box's limits there are neither independent nor meaningful; tiny changes of the
    rotation swing those two angles by up to π and the clamp jumps; and the box's corners are
    not a physical range of motion. Use :class:`SwingTwist` for ball joints.
    """

    lower: Array
    upper: Array
    seq: str = eqx.field(static=True, default="XYZ")
    _event_ndims: ClassVar[dict[str, int]] = {"lower": 1, "upper": 1}
    _regroup: ClassVar[bool] = False  # see _batched

    def __init__(self, lower, upper, seq: str = "XYZ"):
        _parse_seq(seq)
        self.lower = _as_array(lower, "lower", (3,))
        self.upper = _as_array(upper, "upper", (3,))
        proper = seq[0].lower() == seq[2].lower()
        mid = (0.0, PI) if proper else (-PI / 2, PI / 2)
        for i in (0, 2):
            _check_range(f"lower[{i}]", self.lower[..., i], -PI, PI)
            _check_range(f"upper[{i}]", self.upper[..., i], -PI, PI)
        _check_range("lower[1]", self.lower[..., 1], *mid)
        _check_range("upper[1]", self.upper[..., 1], *mid)
        _check_order("lower", self.lower, "upper", self.upper)
        self.seq = seq

    @classmethod
    def from_degrees(cls, lower, upper, seq: str = "XYZ") -> EulerBox:
        return cls(_deg2rad(lower), _deg2rad(upper), seq)

    def _clamp(self, q):
        return _euler_box_parts(q, self.lower.astype(q.dtype), self.upper.astype(q.dtype), self.seq)[0]

    def _clamp_out(self, q):
        return _euler_box_clamp(q, self.lower.astype(q.dtype), self.upper.astype(q.dtype), self.seq)

    def _violation(self, q):
        return _euler_box_violation(q, self.lower.astype(q.dtype), self.upper.astype(q.dtype), self.seq)


def _euler_box_parts(qn: Array, lower: Array, upper: Array, seq: str, store: bool = False) -> tuple[Array, tuple]:
    """``EulerBox._clamp`` of canonical unit ``qn``: the clamped rotation ``(..., 4)`` (not
    canonical), and what its derivative needs: the clamped half angles' cosines and sines, the
    masks where each angle is inside its range, the gimbal-lock masks.

    No angle is computed: the Euler triple's half-angle unit vectors come from
    :func:`~jaxlimits._maps._euler_half_vectors`, the first and third are clamped on the circle
    by :func:`clamp_half_angle`, the middle (a half angle in [-π/4, π/2]) is clipped by the
    same sign test, and the output is the product of the three elementary quaternions. Only the
    limits' own sines and cosines are taken. A/B against the atan2 / mod / sin / cos form, 10^6
    rotations, ns per rotation, medians of 5 rounds in separate processes, mmap off: float32
    clamp 84–95 -> 30–37, clamp+VJP 201–240 -> 98–114, jax.jvp 147–182 -> 74–93; float64 clamp
    122–128 -> 102–112, clamp+VJP 307–322 -> 189–192; default allocator, float32: clamp 99 ->
    55, clamp+VJP 220 -> 96; 10^4 float32: clamp 120 -> 34, clamp+VJP 393 -> 71. The results
    agree to rounding (tests: the SciPy reference, fusion consistency).

    ``store``: the cosines and sines written out once (:func:`_stacked`), for the derivative,
    whose forward and reverse passes read them in several fusions."""
    c, s, lock0, lock_pi = _euler_half_vectors([qn[..., i] for i in range(4)], _euler_layout(seq))
    # The first and third half vectors written out once (_stored) and each angle's choice made
    # once (``once``): those vectors flip sign at an angle of ±π and the clamp's ends swap at a
    # tie, so copies that XLA re-evaluated per fusion, rounding differently, mixed the components
    # of different answers (clamped rotations off by up to 137° in
    # tests/test_fusion_consistency.py). The middle's is continuous. (As one (n, 6) _stacked
    # array instead, XLA added a transposing copy: clamp 25-28 -> 68-77 ns at 10^6 float32.)
    like = jax.lax.stop_gradient(qn[..., 0])
    c = [_stored(x, like) if i != 1 else x for i, x in enumerate(c)]
    s = [_stored(x, like) if i != 1 else x for i, x in enumerate(s)]
    # The middle's clip is the same clamp: its range and limits span at most π, so an angle
    # outside [lower, upper] is nearer by angle to the end it passed (a tie only where both
    # ends are one point); its half angle lies in [-π/4, π/2], cos >= 0.
    free = [None] * 3
    for i in range(3):
        c[i], s[i], free[i] = _clamp_half_angle(c[i], s[i], lower[..., i], upper[..., i], once=True)
    if store:
        c, s = (jnp.unstack(_stacked(*x), axis=-1) for x in (c, s))
    return _stacked(*_euler_quat(c, s, seq)), (c, s, tuple(free), lock0, lock_pi)


def _euler_box_out(q: Array, lower: Array, upper: Array, seq: str, store: bool = False) -> tuple[Array, tuple]:
    """``EulerBox.clamp`` and the auxiliaries of :func:`_euler_box_parts`, plus the valid mask."""
    qn = _prepare(q)
    out, aux = _euler_box_parts(qn, lower, upper, seq, store)
    return _canonical_output(qn, out), aux + (~jnp.isnan(qn[..., 0]),)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _euler_box_clamp(q: Array, lower: Array, upper: Array, seq: str) -> Array:
    """``EulerBox.clamp`` with its derivative in q written out (the limits' through autodiff).

    The Euler angles are invariant to q's scale and sign, so their tangent comes from q itself
    (:func:`_euler_tangent`: three planar-angle derivatives), with no normalization's; each is
    kept where the angle is inside its range (0 where clamped); the output's is
    :func:`_euler_quat_tangent` (``½ (0, ω) ⊗ out + ½ out ⊗ (0, dθ u)``), linear in the output,
    so the canonical sign carries over. The angle tangents are written out once
    (component-major, behind :func:`_stored`) before the output's stack: XLA otherwise
    re-evaluated them, and in reverse mode their cotangents, inside each output component's
    scalar code. Against autodiff through the normalization, ``atan2``s, stacks and slices
    (A/B, 10^6 rotations, clamp+VJP, with the stored cosines and sines of
    :func:`_euler_box_parts`): float32 204–216 -> 146–176 ns, float64 354–367 -> 216–223 ns
    (with the atan2 form of the clamp). Not ``_materialized`` for the stores (an identity
    product, which XLA now runs as a single-threaded YNNPACK kernel: ~17 ns per rotation for an
    ``(n, 3)`` array; in-process A/B with ``jax.clear_caches()`` between the builds, 10^6
    float32: clamp+VJP 150–176 -> 102–109, jax.jvp 126–136 -> 75–80).
    """
    return _euler_box_out(q, lower, upper, seq)[0]


@functools.partial(_euler_box_clamp.defjvp, symbolic_zeros=True)
def _euler_box_clamp_jvp(seq, primals, tangents):
    q, lower, upper = primals
    dq, dlo, dhi = tangents
    out, tan, aux = _limits_jvp(lambda lo, hi: _euler_box_out(q, lo, hi, seq, True), lower, upper, dlo, dhi)
    if not _is_zero(dq):
        tan = tan + _euler_box_q_tangent(q, dq, out, aux, seq)
    return out, tan


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _euler_box_violation(q: Array, lower: Array, upper: Array, seq: str) -> Array:
    """``EulerBox.violation``: the base class's value (the angle to ``_clamp``'s rotation), its
    tangent through the clamp's written-out derivative (:func:`_euler_box_clamp`) instead of
    autodiff through ``_clamp``. A/B, 10^5 float32 rotations, ns per rotation, interleaved,
    best of 15, two processes: the gradient of ``f(clamp(q)) + violation(q)`` (README, "A limit
    inside an optimizer") 279–310 -> 96–141 (the layer alone 43), of the violation alone 98–143
    -> 82–99; gradients within 1.3e-5 relative where they exceed 1e-3 (near gimbal lock, entries
    ~200), ~1e-7 instead of 0 inside (the clamp's rounding). Along the limits' tangents alone
    (no tangent of q) it is autodiff through the value, as before: that way was faster there
    (the gradient w.r.t. the limit 31 against 41). Hinge, whose clamp also has a written-out
    derivative, was slower so (the violation's gradient 16 -> 50)."""
    return _euler_box_violation_value(q, lower, upper, seq)


def _euler_box_violation_value(q, lower, upper, seq):
    return _violation_of(_prepare(q), lambda qn: _euler_box_parts(qn, lower, upper, seq)[0])


@functools.partial(_euler_box_violation.defjvp, symbolic_zeros=True)
def _euler_box_violation_jvp(seq, primals, tangents):
    live = [i for i, t in enumerate(tangents) if not _is_zero(t)]

    def f(*args):  # the violation along the arguments with a tangent, the others fixed
        a = list(primals)
        for i, x in zip(live, args):
            a[i] = x
        if _is_zero(tangents[0]):
            return _euler_box_violation_value(*a, seq)
        # the written-out clamp takes q itself (it normalizes q inside), not the normalized qn
        return _violation_of(_prepare(a[0]), lambda _: _euler_box_clamp(*a, seq))

    if not live:
        out = _euler_box_violation_value(*primals, seq)
        return out, jnp.zeros_like(out)
    return jax.jvp(f, [primals[i] for i in live], [tangents[i] for i in live])


def _euler_box_q_tangent(q, dq, out, aux, seq):
    c, s, free, lock0, lock_pi, valid = aux
    # q itself (finite where valid; the angles' tangent is scale and sign invariant)
    qc = [jnp.where(valid, q[..., i], 1 if i == 0 else 0) for i in range(4)]
    d_angles = _euler_tangent(qc, jnp.unstack(dq, axis=-1), lock0, lock_pi, _euler_layout(seq))
    # zeros, not products with a 0 mask: no NaN of an invalid row meets the cotangent
    d_angles = [jnp.where(f & valid, t, 0) for f, t in zip(free, d_angles)]
    # Written out once, component-major, behind an exact divide by 1 (_stored, by the stored
    # cosine c[0]: no extra pass; NaN only in invalid rows, which the selects on either side
    # zero), in both directions. Through _stacked (a plain stack and moveaxis here: these are
    # tangents), a user's vmap lost the store (per example the axis move is no move, and XLA
    # folded the slices of the stack), and reverse mode computed the angles' cotangents once
    # for each of q's four, element by element, inside the fusion that stacks them (A/B, 10^6
    # float32, mmap off, one process per build, best of 9: the VJP of vmap(clamp) 124-234 ->
    # 65-75 ns; jax.jvp of the batch call 30-37 -> 28-35)
    d_angles = jnp.unstack(_stored(jnp.stack(d_angles, 0), jax.lax.stop_gradient(c[0])), axis=0)
    outc = [jnp.where(valid, out[..., i], 0) for i in range(4)]
    tan = _euler_quat_tangent(outc, c, s, d_angles, seq)
    return _stacked(*[jnp.where(valid, t, 0) for t in tan])


# ----------------------------------------------------------------------------- swing-twist


class _SwingTwistBase(JointLimit):
    """Shared pipeline of the swing-twist limits: frame, decomposition, twist clamp, recompose;
    subclasses supply the swing's 2D projection in ``space`` (``_project_swing``)."""

    twist: Array  # (..., 2)
    frame: Array | None
    twist_axis: str = eqx.field(static=True)
    space: str = eqx.field(static=True)
    order: str = eqx.field(static=True)
    _event_ndims: ClassVar[dict[str, int]] = {"twist": 1, "frame": 1}
    _tangent_pieces: ClassVar[bool] = True  # see _tangent_in_pieces
    _given_multipliers: ClassVar[bool] = True

    def _project_swing(self, u: Array) -> Array:  # (..., 2) in ``space`` -> admissible (..., 2)
        raise NotImplementedError

    def _clamp(self, q):
        dtype = q.dtype
        qc = [q[..., i] for i in range(4)]
        if self.frame is not None:  # F* ⊗ q, and F ⊗ out below, on component lists
            # normalized: the swing is then a unit quaternion for any F, also when a derivative
            # moves F off the unit sphere (_qvec_w_moved's tangent relies on it; F's gradient is
            # then the one tangent to the sphere)
            f = quat_normalize(self.frame.astype(dtype))
            fc = [f[..., i] for i in range(4)]
            qc = _mul_sparse([fc[0], -fc[1], -fc[2], -fc[3]], qc)
        # q's components written out once, component-major (_stacked: one (4, n) pass), with a
        # frame and in the tangent's pieces. With a frame, XLA otherwise evaluated F* ⊗ q again
        # in each fusion reading it, the output's stack included, per output component
        # (in-process A/B, 10^6 float32, mmap off, ns per rotation, qvec with a frame: clamp
        # 208 -> 20, clamp+VJP 244 -> 58, jax.jvp 632 -> 74); in the pieces, forward mode read
        # q's components from the (n, 4) input in each of its fusions (stored everywhere: qvec
        # jax.jvp 212 -> 86, mrp 141 -> 124, expmap 217 -> 172; clamp and clamp+VJP within
        # noise, qvec 24.5 -> 25.4 and 69.0 -> 64.6, medians of 9). Not in a plain clamp, whose
        # temporaries it took from 32.0 to 34.3 MB at 10^6 float32, past glibc's 32 MiB mmap
        # threshold (default allocator: qvec clamp 21.5 -> 32.8 ns in a bench run).
        if self.frame is not None or multipliers_given():
            qc = jnp.unstack(_stacked(*qc), axis=-1)
        axis = _axis_index(self.twist_axis)
        jk = ((axis + 1) % 3, (axis + 2) % 3)
        swing_first = self.order == "swing_twist"
        s, (tw, tp, *_) = _swing_parts(tuple(qc), axis, swing_first)
        # The swing's tangents stored (each read along several paths in reverse mode): expmap's
        # cotangent of q was otherwise computed inside the (n, 4) fusion that sums q's padded
        # component cotangents, element by element (A/B at 262144 f32: clamp+VJP 136 -> 108 ns;
        # qvec and mrp unchanged)
        s = tuple(_stored_tangent(x) for x in s)
        if multipliers_given():
            # In a piece of a tangent that takes the value's Newton multipliers there is no Newton
            # loop, whose inputs XLA stored: the swing is stored instead. Without it, forward
            # mode's (n, 2) tangent fusion re-read q and recomputed the swing per element (A/B
            # at 10^6 float32, jax.jvp of the qvec clamp: 187 -> 233 ns; stored: 186).
            s = tuple(_stored(x, jax.lax.stop_gradient(x)) for x in s)
        tw_sign = _sign_where(tw < 0, dtype)  # q canonical => tw >= 0; keep safe
        tl = self.twist.astype(dtype)
        twist = [None] * 4
        twist[0], twist[1 + axis] = clamp_half_angle(tw * tw_sign, tp * tw_sign, tl[..., 0], tl[..., 1])
        u = _stored_tangent(self._project_swing(_swing_to_space(s, jk, self.space)))
        sc = _space_to_swing(u, axis, jk, self.space, s)
        # Component lists with structural zeros: 8 of the 16 products, and reverse mode does not
        # carry cotangents for the zeros through stacks and slices.
        cols = _mul_sparse(sc, twist) if swing_first else _mul_sparse(twist, sc)
        if self.frame is not None:
            # each component of F ⊗ out reads all four of out's: stored first, or XLA evaluated
            # the whole recomposition four times per output component (qvec clamp 208 -> 94 ns
            # in the A/B above, before q's components were stored)
            cols = _mul_sparse(fc, jnp.unstack(_stacked(*cols), axis=-1))
        # Stored before clamp's canonical sign reads it. _stacked rather than _materialized of
        # the minor-axis stack (A/B at 262144 f32: clamp qvec 21.7 -> 19.5 ns, mrp 22.3 -> 18.6,
        # expmap 49.2 -> 42.2; clamp+VJP qvec 34.2 -> 31.1, mrp and expmap within ±3%; outputs
        # and gradients bit-identical). Hinge and Ellipsoid, tried the same way, got slower.
        return _stacked(*cols)


class SwingTwist(_SwingTwistBase):
    """Swing-twist limit: twist interval about ``twist_axis``, swing inside an elliptical disk.

    Args:
        twist: ``(lo, hi)``, radians, ``-π <= lo <= hi <= π``: the twist angle (in [-π, π], of
            the canonical quaternion) is clamped with :func:`clamp_angle`, to the limit nearest
            by angle (MoTo and Jolt clamp sin(θ/2), which sends some rotations to the far one).
        swing: ``(a1, a2)``, radians in (0, π]: the largest swing angle about the two axes
            perpendicular to the twist axis (for x: about y, then z; for y: z then x; for z:
            x then y). Each may be a pair ``(negative side, positive side)`` for an asymmetric
            limit: the boundary is then four quarter-ellipses that meet with matching tangents
            on the axes (still convex). As an array: ``(..., 2)`` symmetric, ``(..., 2, 2)``
            asymmetric, so a ``(2, 2)`` array is one asymmetric limit; for two joints pass the
            pair ``(a1, a2)`` of ``(2,)`` arrays.
        twist_axis: ``"x"``, ``"y"`` or ``"z"`` (static).
        space: where the swing is clamped (static): ``"qvec"`` (the swing quaternion's vector
            part, radii sin(a/2); the talk's default), ``"expmap"`` (radii a) or ``"mrp"``
            (radii tan(a/4)).
        order: ``"swing_twist"`` (q = swing ⊗ twist) or ``"twist_swing"`` (q = twist ⊗ swing).
        frame: optional constant unit quaternion F that places the limit in the joint frame
            (offset cones): the limit applies to ``F* ⊗ q`` and the result is mapped back by
            ``F ⊗ ·``, so the limit's centre is F and its axes are F's. F is normalized
            inside the clamp, so its gradient is the one tangent to the unit sphere.
    """

    swing: Array  # (..., 2, 2): [swing axis][negative side, positive side], radians
    _event_ndims: ClassVar[dict[str, int]] = {"twist": 1, "swing": 2, "frame": 1}

    def __init__(self, twist, swing, *, twist_axis="x", space="qvec", order="swing_twist", frame=None):
        _axis_index(twist_axis)
        _check_space_order(space, order)
        self.twist, self.swing = _twist_swing_params(twist, swing)
        self.frame = _check_unit_frame(frame)
        self.twist_axis, self.space, self.order = twist_axis.lower(), space, order

    @classmethod
    def from_degrees(cls, twist, swing, **kwargs) -> SwingTwist:
        return cls(_deg2rad(twist), _deg2rad(swing), **kwargs)

    def _project_swing(self, u):
        return _project_quadrants(u, _SPACE_RADIUS[self.space](self.swing.astype(u.dtype)))


# ----------------------------------------------------------------------------- volume limits


class EllipticCylinder(JointLimit):
    """The talk's cheap variant: no decomposition; the quaternion vector v (w >= 0) has its
    twist-axis component clamped to [sin(lo/2), sin(hi/2)] and its other two components to the
    ellipse with radii sin(a/2) (pairs (negative, positive) allowed, as in :class:`SwingTwist`).

    Args:
        twist: ``(lo, hi)`` radians in [-π, π]; swing: ``(a1, a2)`` radians in (0, π];
        twist_axis: ``"x"``, ``"y"`` or ``"z"`` (static).

    If the two clamps together leave the unit ball (|v| > 1, only when both limits exceed
    90°), the swing part is shrunk onto it, keeping the twist component; w = sqrt(1 - |v|²),
    computed from q's own w (``_qvec_w_moved``: admissible rotations come back unchanged).
    At w = 0 (angle π) v and -v are the same rotation and the closer of their two clamps is
    returned (for w <= 4·sqrt(eps)).
    """

    twist: Array
    swing: Array
    twist_axis: str = eqx.field(static=True, default="x")
    _event_ndims: ClassVar[dict[str, int]] = {"twist": 1, "swing": 2}
    _regroup: ClassVar[bool] = False  # see _batched
    _tangent_pieces: ClassVar[bool] = True  # see _tangent_in_pieces

    def __init__(self, twist, swing, *, twist_axis="x"):
        _axis_index(twist_axis)
        self.twist, self.swing = _twist_swing_params(twist, swing)
        self.twist_axis = twist_axis.lower()

    @classmethod
    def from_degrees(cls, twist, swing, **kwargs) -> EllipticCylinder:
        return cls(_deg2rad(twist), _deg2rad(swing), **kwargs)

    def _clamp(self, q):
        return _closer_of_antipodes(q, self._clamp_vec)

    def _clamp_vec(self, w, v):
        dtype = v.dtype
        axis = _axis_index(self.twist_axis)
        jk = ((axis + 1) % 3, (axis + 2) % 3)
        tl = _limit_constant(jnp.sin(self.twist.astype(dtype) / 2))
        sr = _limit_constant(jnp.sin(self.swing.astype(dtype) / 2))
        vt = jnp.clip(v[..., axis], tl[..., 0], tl[..., 1])
        u = _stored_tangent(_project_quadrants(jnp.stack([v[..., jk[0]], v[..., jk[1]]], -1), sr))
        # Keep the twist component; if the two clamps leave the unit ball, shrink the swing
        # part onto it (radially in the swing plane), which stays inside both clamps.
        room = 1 - vt * vt
        u2 = _sum_last(u * u)
        big = u2 > room
        # double where, and the root's gradient 0 at 0: at a twist limit of ±π (vt = ±1) room is
        # 0, and sqrt's infinite slope there, times the where's zero, was a NaN gradient
        shrink = _safe_sqrt(jnp.where(big, room / jnp.where(big, u2, 1), 1))
        u = jnp.where(big[..., None], u * shrink[..., None], u)
        comp = [None, None, None]
        comp[axis], comp[jk[0]], comp[jk[1]] = vt, u[..., 0], u[..., 1]
        # shrunk onto the unit ball: w is 0 there (from q's w and v it would be the rounding of
        # |q|² - 1, up to sqrt(2 eps), and a re-clamp took such rows for angle ~π - 2 sqrt(eps)).
        # An admissible q with w below ~sqrt(eps), whose |v|² rounds past room, also gets w = 0
        # (it moves by ~2w, within contains' default atol); zeroing only where the shrink moved
        # the point by more than 8 eps took the largest float32 re-clamp violation 2.8e-4 -> 1.2e-3.
        w = jnp.where(big, 0, _qvec_w_moved(w, jnp.unstack(v, axis=-1), comp))
        return jnp.stack([w, *comp], -1)


def _near_angle_pi(q: Array) -> Array:
    """Canonical q with w within 4·sqrt(eps) of 0 (the noise level of w = sqrt(1 - |v|²)),
    where v and -v are both candidates."""
    return q[..., 0] <= 4 * math.sqrt(_eps(q.dtype))


def _closer_of_antipodes(q: Array, clamp_vec) -> Array:
    """``clamp_vec(v)`` of the quaternion vector, and at w = 0 also of -v, the closer of the two.

    At w = 0, v and -v are the same rotation but a set that is not symmetric about the origin
    may hold only one of them: take the closer of the two clamps there (w within 4·sqrt(eps) of
    0, the noise level of w = sqrt(1 - |v|²)).
    """
    # One traced clamp_vec in a 2-step loop over the sign, not two copies: half the compiled
    # code and compile time, same work. v is read from outside and the loop carries only the
    # chosen clamp: neither ±v nor the two clamps are ever stacked.
    v = q[..., 1:]
    near0 = _near_angle_pi(q)

    def step(carry, s):
        o_prev, d_prev = carry
        o = clamp_vec(q[..., 0], s * v)
        d = jnp.abs(_sum_last(q * o))
        use = (s > 0) | (near0 & (d > d_prev))  # the +v clamp first, then -v where closer at w = 0
        return (jnp.where(use[..., None], o, o_prev), jnp.where(use, d, d_prev)), None

    init = (jnp.zeros_like(q), jnp.zeros_like(q[..., 0]))
    (out, _), _ = jax.lax.scan(step, init, jnp.array([1, -1], q.dtype))
    return out


def _vec_to_quat_onto_ball(w: Array, v: Array, c: Array) -> Array:
    """The quaternion with vector part c ``(..., 3)`` (pulled onto the unit ball where rounding
    left it outside), a moved copy of the vector part v of the unit quaternion (w, v): w by
    :func:`_qvec_w_moved`."""
    n2 = _sum_last(c * c, keepdims=True)
    big = n2 > 1
    c = jnp.where(big, c * _rsqrt(jnp.where(big, n2, 1)), c)
    w = _qvec_w_moved(w, jnp.unstack(v, axis=-1), jnp.unstack(c, axis=-1))
    return jnp.concatenate([w[..., None], c], -1)


class Ellipsoid(JointLimit):
    """The quaternion vector v (w >= 0) clamped to the solid ellipsoid with radii sin(a_i/2).

    Args:
        angles: ``(ax, ay, az)`` (``(..., 3)``), radians in (0, π]: the largest rotation about
            each coordinate axis.
    """

    angles: Array
    _event_ndims: ClassVar[dict[str, int]] = {"angles": 1}

    def __init__(self, angles):
        self.angles = _as_array(angles, "angles", (3,))
        _check_range("angles", self.angles, 0.0, PI, open_lo=True)

    @classmethod
    def from_degrees(cls, angles) -> Ellipsoid:
        return cls(_deg2rad(angles))

    def _clamp(self, q):
        c = project_ellipsoid(q[..., 1:], _limit_constant(jnp.sin(self.angles.astype(q.dtype) / 2)))
        # c's cotangents stored once: each of the three dp_i cotangents had recomputed them (A/B:
        # f32 95–119 -> 79–110 ns, f64 314 -> 286). Onto the unit ball and w per component, the
        # output through _stacked: written on (..., 3) arrays and stored by _materialized, the
        # transposes of the broadcasts, the sum and the stack were (..., 3) pads, a reduction
        # and an identity product (YNNPACK kernels). Alternating processes, 10^6 rotations, clamp
        # + VJP: float32 69.9–76.7 -> 57.1–62.7 ns, float64 149.8–159.2 -> 124.8–141.9; the
        # clamp unchanged (16–22 and 42–49 ns), its gradients bit-identical.
        cs = [_stored_tangent(x) for x in jnp.unstack(c, axis=-1)]
        n2 = sum(x * x for x in cs)
        big = n2 > 1
        k = jnp.where(big, _rsqrt(jnp.where(big, n2, 1)), 1)
        cs = [x * k for x in cs]
        return _stacked(_qvec_w_moved(q[..., 0], [q[..., i] for i in (1, 2, 3)], cs), *cs)


# ----------------------------------------------------------------------------- convex hulls (GJK)


# The hulls' point preprocessing runs as jitted functions: called eagerly (a limit built from
# concrete points, the usual case), one small compile per point count and dtype instead of one
# per primitive: a ConvexHull of 32 quaternions took 1.7 s to construct op by op, a SwingHull
# 1.0 s. Inside a user's jit they are inlined (and differentiable in the points).


@jax.jit
def _canonical_qvecs(q: Array) -> Array:
    """Unit quaternions ``(n, 4)``, any norm and sign -> their canonical quaternion vectors."""
    return quat_canonical(quat_normalize(q))[:, 1:]


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _swing_points(q: Array, axis: int, swing_first: bool, space: str, frame: Array | None) -> Array:
    """Quaternions ``(n, 4)`` (measured poses) -> their swings' 2D points in ``space`` (in the
    limit frame ``F* ⊗ q`` when a frame is given)."""
    qp = quat_canonical(quat_normalize(q))
    if frame is not None:
        qp = quat_canonical(quat_mul(quat_conj(frame.astype(qp.dtype)), qp))
    s, _ = _decompose(qp, axis, swing_first)
    return _swing_to_space(quat_canonical(s), ((axis + 1) % 3, (axis + 2) % 3), space)


@functools.partial(jax.jit, static_argnums=1)
def _pulled_back_columns(a: Array, bound: float) -> tuple[Array, ...]:
    """The points' columns, norms above ``bound`` (rounding excess) pulled back onto it."""
    n2 = jnp.sum(a * a, -1, keepdims=True)
    return _columns(jnp.where(n2 > bound**2, a * (bound * _rsqrt(jnp.where(n2 > bound**2, n2, 1))), a))


def _hull_columns(a: Array, name: str, dim: int, bound: float, given: tuple[int, ...]) -> tuple[Array, ...]:
    """The columns of ``(n, dim)`` finite points with norm <= bound (small rounding excess is
    pulled back). ``given``: the shape the user passed (``(n, 4)`` quaternions are converted
    to ``(n, dim)`` before this), for the message."""
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != dim:
        raise ValueError(f"{name} must have shape (n, 4) (quaternions) or (n, {dim}) with n >= 1, got {given}")
    v = _concrete(a)
    if v is not None:
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite")
        n = np.linalg.norm(v, axis=-1)
        if np.any(n > bound * (1 + 1e-6)):
            raise ValueError(f"{name} must have norm <= {bound:.6g} (inside the space), got max {n.max():.6g}")
    return _pulled_back_columns(a, float(bound))


class ConvexHull(JointLimit):
    """The quaternion vector v (w >= 0) clamped to the convex hull of given rotations.

    Args:
        points: ``(n, 4)`` unit quaternions (e.g. measured poses; sign does not matter, each is
            made canonical and its vector part taken) or ``(n, 3)`` quaternion vectors
            (norm <= 1), n >= 1. Degenerate hulls (one point, collinear, coplanar) are allowed.
        max_iters: GJK cap (static), see :func:`project_convex`.

    ``clamp`` returns the rotation whose quaternion vector is the hull's closest point to v
    (hull ⊂ unit ball, so w = sqrt(1 - |c|²) exists); at w = 0 the closer of the clamps of v and
    -v. Gradients w.r.t. q and the points (through the active vertex / edge / face). One hull
    per object; vmap over a function of the points for several joints.

    The points are stored as their 3 coordinate arrays ``columns`` (see :class:`Polytope` for
    why); ``points`` gives the ``(n, 3)`` array.
    """

    columns: tuple[Float[Array, " n"], ...]
    max_iters: int = eqx.field(static=True)

    def __init__(self, points, *, max_iters: int = 64):
        a = _as_array(points, "points")
        given = tuple(a.shape)
        if a.ndim == 2 and a.shape[1] == 4:
            a = _canonical_qvecs(a)
        self.columns = _hull_columns(a, "points", 3, 1.0, given)
        self.max_iters = int(max_iters)

    @property
    def points(self) -> Array:
        """The hull's quaternion vectors, ``(n, 3)``."""
        return jnp.stack(self.columns, -1)

    def _clamp(self, q):
        hull = Polytope(columns=[c.astype(q.dtype) for c in self.columns])
        filler = _stopping_query(hull, q.dtype)  # one for all chunks
        # the whole clamp chunk by chunk (the hull is one for all rotations, nothing to
        # broadcast): the two clamps of ±v and their quaternions never exist at full size (peak
        # 4.7x the input at 10^6 rotations). Differentiated, the clamp on the whole batch, with
        # only project_convex chunked inside it: linearized through the clamp's lax.map, each
        # chunk's project_convex had been a loop of its own inside the scan. A/B of clamp+VJP,
        # _gjk._tangent_materialized in both (same process, ns per rotation, float32 / float64):
        # 10^5 2608 / 2724 -> 2009 / 2431, 10^6 2389 / 2595 -> 1911 / 2484; the VJP's peak 50x /
        # 49x at 10^5 either way. jit(clamp) of 10^5 rotations traces in 0.42 s instead of 0.31,
        # and its clamp+VJP compiles in 3.85 s instead of 4.31.
        flat = _chunked_whole_derivative(functools.partial(_hull_clamp_flat, max_iters=self.max_iters),
                                         q.reshape(-1, 4), hull, filler)
        return flat.reshape(q.shape)


def _hull_clamp_flat(q: Array, hull: Polytope, filler: Array, max_iters: int) -> Array:
    # As _closer_of_antipodes, with both queries in one GJK batch: v, and -v where w is near
    # 0, elsewhere a point where GJK stops at once (see _stopping_query). One loop: a single
    # rotation takes ~half the GJK iterations of two passes, one after the other; and at
    # large batches the alt half (a GJK chunk of its own) stops at once.
    v = q[:, 1:]
    near0 = _near_angle_pi(q)
    alt = jnp.where(near0[:, None], -v, filler)
    p = jnp.concatenate([v, alt])
    c = project_convex(p, hull, max_iters=max_iters)
    o, o_alt = jnp.split(_vec_to_quat_onto_ball(jnp.concatenate([q[:, 0], q[:, 0]]), p, c), 2)
    closer = near0 & (jnp.abs(_sum_last(q * o_alt)) > jnp.abs(_sum_last(q * o)))
    return jnp.where(closer[:, None], o_alt, o)


_SPACE_BOUND = {"qvec": 1.0, "expmap": PI, "mrp": 1.0}


class SwingHull(_SwingTwistBase):
    """Swing-twist limit whose swing lies in the convex hull of given swings (2D), twist in an
    interval: :class:`SwingTwist` with the ellipse replaced by a polygon.

    Args:
        twist: ``(lo, hi)`` radians, as in :class:`SwingTwist`.
        points: ``(n, 4)`` unit quaternions (their swing parts in the limit frame are taken, so
            measured poses can be passed directly) or ``(n, 2)`` swing coordinates in ``space``
            (the swing's two components perpendicular to the twist axis, in the order of
            :class:`SwingTwist`'s swing axes; qvec: norm <= 1, expmap: <= π, mrp: <= 1).
        twist_axis, space, order, frame: as in :class:`SwingTwist` (static / constant).
        max_iters: GJK cap (static).

    The points are stored as their 2 coordinate arrays ``columns`` (see :class:`Polytope` for
    why); ``points`` gives the ``(n, 2)`` array.
    """

    columns: tuple[Float[Array, " n"], ...]
    max_iters: int = eqx.field(static=True)
    _tangent_pieces: ClassVar[bool] = False  # GJK runs in chunks of its own (see _tangent_in_pieces)

    def __init__(self, twist, points, *, twist_axis="x", space="qvec", order="swing_twist", frame=None,
                 max_iters: int = 64):
        axis = _axis_index(twist_axis)
        _check_space_order(space, order)
        self.twist = _twist_param(twist)
        self.frame = _check_unit_frame(frame)
        self.twist_axis, self.space, self.order = twist_axis.lower(), space, order
        a = _as_array(points, "points")
        given = tuple(a.shape)
        if a.ndim == 2 and a.shape[1] == 4:
            a = _swing_points(a, axis, order == "swing_twist", space, self.frame)
        self.columns = _hull_columns(a, "points", 2, _SPACE_BOUND[space], given)
        self.max_iters = int(max_iters)

    @classmethod
    def from_degrees(cls, twist, points, **kwargs) -> SwingHull:
        """The twist interval in degrees; ``points`` as in the constructor (rotations, or swing
        coordinates in the limit's space, not converted)."""
        return cls(_deg2rad(twist), points, **kwargs)

    @property
    def points(self) -> Array:
        """The hull's swing coordinates, ``(n, 2)``."""
        return jnp.stack(self.columns, -1)

    def _project_swing(self, u):
        hull = Polytope(columns=[c.astype(u.dtype) for c in self.columns])
        return project_convex(u, hull, max_iters=self.max_iters)
