"""Test helpers: tolerances, sign-insensitive comparison, a limit's outputs (and gradients) from
one compiled program on padded batches, finite differences, jaxpr walks. The samplers live in
experiments/problems.py (shared with the experiments) and are re-exported here."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from experiments.problems import all_seqs, near_pi_quats, random_quats, singular_quats  # noqa: F401

# Tolerances named by the acceptance criteria.
TOL = {np.float32: 1e-5, np.float64: 1e-12}


def tol(dtype) -> float:
    return TOL[np.dtype(dtype).type]


def quat_close_up_to_sign(a, b) -> np.ndarray:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))


# clamp, violation and contains (default atol) in one compiled program: XLA shares their common
# work (the decomposition, the projection), so the three compile in about half the time they
# take as three programs (2048 rotations, float32, -O0: 0.45-0.48 s against 0.96-1.04 s for
# SwingTwist, EulerBox, EllipticCylinder; 2.2 s against 4.2 s for a 32-point ConvexHull).
_FORWARD = jax.jit(lambda lim, x: (lim.clamp(x), lim.violation(x), lim.contains(x)))
PAD = 2048  # rows of :func:`forward`'s padded batch: one compile per limit structure and dtype


def _padded(x, fill=(1.0, 0.0, 0.0, 0.0)) -> tuple[np.ndarray, int]:
    """Rotations ``x (n, 4)``, n <= PAD, padded to PAD rows with ``fill`` (in NumPy: eager jax ops
    compile once per shape each), and n."""
    x = np.asarray(x)
    n = x.shape[0]
    assert x.ndim == 2 and x.shape[1] == 4 and n <= PAD, x.shape
    return np.concatenate([x, np.broadcast_to(np.asarray(fill, x.dtype), (PAD - n, 4))]), n


def forward(lim, x, fill=(1.0, 0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(lim.clamp(x), lim.violation(x), lim.contains(x))`` for rotations ``x (n, 4)``, n <= PAD,
    as NumPy arrays, computed on x padded to PAD rows with ``fill``, so every batch size shares
    one compile."""
    xp, n = _padded(x, fill)
    return tuple(np.asarray(a)[:n] for a in _FORWARD(lim, xp))


def _forward_and_grad(lim, x, w):
    def loss(lim_, y):
        c, v = lim_.clamp(y), lim_.violation(y)
        return jnp.sum(v) + jnp.sum(c * w), (c, v)

    (_, (c, v)), (g_lim, g_x) = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(lim, x)
    return c, v, lim.contains(x), g_lim, g_x


_FORWARD_AND_GRAD = jax.jit(_forward_and_grad)


def forward_and_grad(lim, x) -> tuple:
    """:func:`forward` and the gradient of ``sum(violation(x)) + sum(clamp(x) · w)`` (w a fixed
    random (PAD, 4) array, zero on the padding) w.r.t. the limit and x, from one compiled program
    per limit structure and dtype: ``(clamp, violation, contains, gradient w.r.t. the limit's
    arrays (a list of NumPy arrays, summed over the padded batch), gradient w.r.t. x (n, 4))``."""
    xp, n = _padded(x)
    w = np.random.default_rng(2).normal(size=(PAD, 4)).astype(xp.dtype)
    w[n:] = 0
    c, v, inside, g_lim, g_x = _FORWARD_AND_GRAD(lim, xp, w)
    return (np.asarray(c)[:n], np.asarray(v)[:n], np.asarray(inside)[:n],
            [np.asarray(a) for a in jax.tree_util.tree_leaves(g_lim)], np.asarray(g_x)[:n])


def value_and_jacrev(f):
    """``x -> (f(x), jax.jacrev(f)(x))`` for f: R^n -> R^m, jitted as one program (the Jacobian's
    forward pass gives the value: one compile where f and its jacrev took two)."""
    @jax.jit
    def both(x):
        y, pull = jax.vjp(f, x)
        return y, jax.vmap(pull)(jnp.eye(y.size, dtype=y.dtype))[0]

    return both


def fd_jacobian(f, x, eps=None):
    """Float64 central-difference Jacobian of f: R^n -> R^m at x (1-D)."""
    x = np.asarray(x, np.float64)
    eps = eps or np.finfo(np.float64).eps ** (1 / 3) * max(1.0, np.abs(x).max())
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = eps
        cols.append((np.asarray(f(x + e), np.float64) - np.asarray(f(x - e), np.float64)) / (2 * eps))
    return np.stack(cols, -1)


def eqns(jaxpr):
    """Every equation of a (closed) jaxpr, those of nested jaxprs included."""
    for eqn in jaxpr.jaxpr.eqns if hasattr(jaxpr, "jaxpr") else jaxpr.eqns:
        yield eqn
        for p in eqn.params.values():
            if hasattr(p, "eqns") or hasattr(p, "jaxpr"):
                yield from eqns(p)


def scan_lengths(jaxpr) -> list:
    """Lengths of the scans in a (closed) jaxpr, nested ones included."""
    return [e.params["length"] for e in eqns(jaxpr) if e.primitive.name == "scan"]
