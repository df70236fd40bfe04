"""Results that must not depend on how XLA splits the work into fusions.

XLA's CPU backend re-evaluates a cheap value inside every fusion that reads it, and LLVM may
contract ``a·a + b·b`` into an FMA in one fusion and not in another, so two copies of the same
expression can round differently. A branch decided by such a value must therefore be continuous
where the copies can disagree. (A stand-in point for "inside" points, chosen in one fusion and
undone in another, sent boundary points to the closest point of the stand-in: clamp moved
clamped rotations by up to 85°. The swing-twist guard, tested per fusion, made twist_swing
return a swing of norm ~1e-7 for rotations with |(w, v_axis)| within an ulp of eps.)

The contraction happens only in optimized code, and the suite compiles at -O0 (conftest), so
these checks also run once in a fresh process at XLA's default optimization level. Run as a
script (``python tests/test_fusion_consistency.py``) they run in that process.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from helpers import random_quats, singular_quats

import jaxlimits as jl

N_ROT = 100_000


def _angle(a, b):
    d = np.abs(np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), -1))
    return 2 * np.arccos(np.clip(d, 0, 1))


def _boundary_points(radii: np.ndarray, n: int, rng) -> np.ndarray:
    """float32 points on the ellipse / ellipsoid ``radii`` (rounded: within ulps of it), a few
    nudged an ulp or two in or out, the rest on the axes and at random directions."""
    d = rng.normal(size=(n, radii.size))
    d[: n // 8] = np.eye(radii.size)[rng.integers(0, radii.size, n // 8)] * rng.choice([-1, 1], (n // 8, 1))
    p = radii * d / np.sqrt(np.sum(d * d, -1, keepdims=True))
    k = rng.integers(-2, 3, (n, 1))
    return (p * (1 + k * np.finfo(np.float32).eps)).astype(np.float32)


def check_boundary_points_stay(seed: int = 0) -> None:
    """project_ellipse / project_ellipsoid leave a point within ulps of the boundary where it is,
    with the radii traced (jit argument) and folded (closed over), at several batch sizes."""
    rng = np.random.default_rng(seed)
    for radii in (np.array([0.76604444, 0.57357645]), np.array([1.0, 1 / 16]),
                  np.array([0.9659258, 0.76604444, 0.57357645]), np.array([2.0, 0.5, 1 / 64])):
        fn = jl.project_ellipse if radii.size == 2 else jl.project_ellipsoid
        r = jnp.asarray(radii, jnp.float32)
        folded = jax.jit(jax.vmap(lambda x: fn(x, r)))
        traced = jax.jit(jax.vmap(fn, (0, None)))
        for n in (1, 4096):
            p = _boundary_points(radii, n, rng)
            for name, c in (("folded", folded(p)), ("traced", traced(p, r))):
                err = float(np.max(np.abs(np.asarray(c) - p)))
                assert err <= 1e-6 * radii.max(), (fn.__name__, radii, n, name, err)


def check_clamp(n: int = N_ROT, seed: int = 0) -> None:
    """float32 clamp of n random rotations (n / 10 for the hulls) and the singular set, every
    limit type, each limit traced (a jit argument) and folded (closed over), against the
    float64 clamp:

    - the result is admissible: the float64 limit's violation of it is within contains'
      tolerance (16·sqrt(eps_f32));
    - it is as close to q as the float64 result, to the same tolerance (not equal to it: at a
      tie, e.g. the twist midway between its limits, either answer is right);
    - clamping it again moves it by no more than that (idempotence).
    """
    from experiments.bench import limits  # the demo's shoulder ranges, every limit type

    tol = 16 * np.sqrt(np.finfo(np.float32).eps)  # contains' default atol
    traced = jax.jit(lambda lim, x: lim.clamp(x))
    # the float64 reference (clamp and violation: one program, compiled at -O0 like the rest of
    # the suite; only the float32 code under test needs the default level)
    ref64 = jax.jit(lambda lim, x: (lim.clamp(x), lim.violation(x)),
                    compiler_options={"xla_backend_optimization_level": 0})
    for name, lim in limits().items():  # float64 numbers (x64 on): lim.clamp follows q's dtype
        m = n // 10 if "Hull" in name else n  # GJK: ~1 µs per rotation and call
        q64 = np.concatenate([random_quats(m, seed=seed), singular_quats()])
        q = jnp.asarray(q64, jnp.float32)
        q64 = np.asarray(q, np.float64)  # the same rotations
        c64 = np.asarray(ref64(lim, jnp.asarray(q64))[0])
        folded = jax.jit(lambda x, lim=lim: lim.clamp(x))
        for how, clamp in (("traced", lambda x: traced(lim, x)), ("folded", folded)):
            c = clamp(q)
            assert np.all(np.isfinite(np.asarray(c))), (name, how)
            c_64 = jnp.asarray(np.asarray(c, np.float64))
            outside = np.asarray(ref64(lim, c_64)[1])
            farther = _angle(q64, c) - _angle(q64, c64)
            moved = _angle(c, clamp(c))
            for what, err in (("violation", outside), ("farther than f64", farther), ("re-clamp", moved)):
                i = int(np.argmax(err))
                assert err[i] <= tol, (name, how, what, float(np.degrees(err[i])), q64[i].tolist())


def _near_twist_guard(m: int, axis: int, dtype, rng) -> np.ndarray:
    """Unit rotations (rounded to dtype) with |(w, v_axis)| within a few ulps of eps, the
    swing-twist decomposition's singular-set guard, at random twist and swing directions."""
    eps = float(np.finfo(dtype).eps)
    n = eps * (1 + rng.integers(-4, 5, m) * eps)
    phi, psi = rng.uniform(0, 2 * np.pi, (2, m))
    j, k = (axis + 1) % 3, (axis + 2) % 3
    q = np.zeros((m, 4))
    q[:, 0], q[:, 1 + axis] = n * np.cos(phi), n * np.sin(phi)
    q[:, 1 + j], q[:, 1 + k] = np.sqrt(1 - n * n) * np.cos(psi), np.sqrt(1 - n * n) * np.sin(psi)
    return q.astype(dtype)


def check_twist_guard(m: int = 8192, seed: int = 0) -> None:
    """Rotations at the swing-twist guard (|(w, v_axis)| = eps to a few ulps, where one side takes
    twist = identity): swing_twist / twist_swing give unit parts that recompose to q, for each
    named axis and dtype, and every swing-twist limit's float32 clamp of them is a unit
    quaternion that clamping leaves in place (the guard decided once, not per fusion)."""
    from experiments.bench import limits

    rng = np.random.default_rng(seed)
    for dtype in (np.float32, np.float64):
        eps = float(np.finfo(dtype).eps)
        for axis in range(3):
            q = jnp.asarray(_near_twist_guard(m, axis, dtype, rng))
            fns = (jl.swing_twist, jl.twist_swing)
            # both decompositions and their recompositions, one program per dtype and axis
            parts = jax.jit(lambda x, axis=axis: [(a, b, jl.quat_mul(a, b))
                                                  for a, b in (fn(x, "xyz"[axis]) for fn in fns)])(q)
            for fn, (a, b, ab) in zip(fns, parts):
                for what, x in (("first", a), ("second", b)):
                    err = float(np.max(np.abs(np.linalg.norm(np.asarray(x, np.float64), axis=-1) - 1)))
                    assert err <= 16 * eps, (fn.__name__, np.dtype(dtype).name, axis, what, err)
                back = np.abs(np.sum(np.asarray(ab, np.float64) * np.asarray(q, np.float64), -1))
                assert float(np.max(1 - back)) <= 16 * eps, (fn.__name__, np.dtype(dtype).name, axis)
    tol = 16 * np.sqrt(np.finfo(np.float32).eps)
    q = jnp.asarray(np.concatenate([_near_twist_guard(m, a, np.float32, rng) for a in range(3)]))
    traced = jax.jit(lambda lim, x: lim.clamp(x))
    for name, lim in limits().items():
        if not isinstance(lim, (jl.SwingTwist, jl.SwingHull, jl.Hinge)):
            continue
        qq = q[: m // 4] if "Hull" in name else q
        folded = jax.jit(lambda x, lim=lim: lim.clamp(x))
        for how, clamp in (("traced", lambda x, lim=lim: traced(lim, x)), ("folded", folded)):
            c = clamp(qq)
            norm = float(np.max(np.abs(np.linalg.norm(np.asarray(c, np.float64), axis=-1) - 1)))
            assert norm <= 1e-5, (name, how, "norm", norm)
            moved = float(np.max(_angle(c, clamp(c))))
            assert moved <= tol, (name, how, "re-clamp", float(np.degrees(moved)))


def test_boundary_points_stay():
    check_boundary_points_stay()


def test_at_default_optimization_level():
    """The same checks in a fresh process at XLA's default level (the code users run)."""
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_backend_optimization_level" not in f]
    env["XLA_FLAGS"] = " ".join(flags + ["--xla_backend_optimization_level=2"])
    root = Path(__file__).resolve().parents[1]
    env["PYTHONPATH"] = os.pathsep.join([str(root)] + [x for x in [env.get("PYTHONPATH")] if x])
    out = subprocess.run([sys.executable, __file__], env=env, cwd=root, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    assert "ok" in out.stdout


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    check_boundary_points_stay()
    check_twist_guard()
    check_clamp()
    print("ok")
