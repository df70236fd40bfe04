"""Independent float64 NumPy references used by the tests and experiments."""

from __future__ import annotations

import numpy as np


def project_bisection(point, radii, iters: int = 2100):
    """Closest point of the ellipse/ellipsoid by bisection on F(t) = Σ(r p/(r²+t))² − 1.

    Vectorized float64; stops when the bracket cannot shrink further (exact float64 bracket),
    capped at ``iters`` halvings (enough for brackets spanning the whole float64 range).
    Inside points are returned unchanged.
    """
    p = np.asarray(point, np.float64)
    r = np.broadcast_to(np.asarray(radii, np.float64), p.shape)
    pa = np.abs(p)
    outside = np.sum((p / r) ** 2, -1) > 1
    rp = r * pa
    lo = np.zeros(p.shape[:-1])
    hi = np.sqrt(np.sum(rp**2, -1)) + 1.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        f = np.sum((rp / (r**2 + mid[..., None])) ** 2, -1) - 1
        if np.all((mid == lo) | (mid == hi)):
            break
        pos = f > 0
        lo = np.where(pos, mid, lo)
        hi = np.where(pos, hi, mid)
    t = 0.5 * (lo + hi)
    c = r**2 * p / (r**2 + t[..., None])
    return np.where(outside[..., None], c, p)
