"""Shared sampling helpers: random rotations plus the singular sets, on purpose."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Tolerances named by the acceptance criteria.
TOL = {np.float32: 1e-5, np.float64: 1e-12}


def tol(dtype) -> float:
    return TOL[np.dtype(dtype).type]


def random_quats(n: int, seed: int = 0) -> np.ndarray:
    """Uniform random unit quaternions (w, x, y, z), float64, random signs."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _axes(rng, n):
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def singular_quats(seed: int = 1) -> np.ndarray:
    """Identity, tiny angles, angles near and at π, w = 0, the x-swing singularity (w = x = 0),
    rotations about the coordinate axes, gimbal locks of every Euler sequence, and negatives."""
    rng = np.random.default_rng(seed)
    out = [np.array([[1.0, 0, 0, 0]])]
    axes = np.concatenate([np.eye(3), _axes(rng, 8)])
    for ang in [1e-12, 1e-8, 1e-4, 0.5, np.pi / 2, np.pi - 1e-4, np.pi - 1e-7, np.pi]:
        out.append(np.concatenate([np.full((len(axes), 1), np.cos(ang / 2)),
                                   np.sin(ang / 2) * axes], 1))
    # w = 0 and the swing singularity about x (w = x = 0)
    v = _axes(rng, 8)
    out.append(np.concatenate([np.zeros((8, 1)), v], 1))
    yz = rng.normal(size=(8, 2))
    yz /= np.linalg.norm(yz, axis=1, keepdims=True)
    out.append(np.concatenate([np.zeros((8, 2)), yz], 1))
    # gimbal lock for every sequence: middle angle at its lock values
    for seq in all_seqs():
        proper = seq[0].lower() == seq[2].lower()
        for mid in ([0.0, np.pi] if proper else [np.pi / 2, -np.pi / 2]):
            for a, c in rng.uniform(-np.pi, np.pi, (3, 2)):
                xyzw = Rotation.from_euler(seq, [a, mid, c]).as_quat()
                out.append(np.roll(xyzw, 1)[None])
    q = np.concatenate(out)
    return np.concatenate([q, -q])


def all_seqs() -> list[str]:
    tb = ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"]
    pr = ["xyx", "xzx", "yxy", "yzy", "zxz", "zyz"]
    low = tb + pr
    return low + [s.upper() for s in low]


def quat_close_up_to_sign(a, b) -> np.ndarray:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))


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
