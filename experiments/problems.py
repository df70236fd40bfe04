"""Independent float64 NumPy references and problem samplers used by the tests and experiments."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

import jaxlimits as jl

PI = np.pi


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


def hard_set(n: int, dim: int, seed: int = 0):
    """Hard projection problems (NUMERICS.md): radii in [0.2, 1] with the ratio b/a down to
    1e-3 in random orientation, and points far away (1e3–1e12 radii), within 1e-15–1e-3 of the
    boundary, near an axis (off-axis part 1e-16–1e-4 of it), exactly on an axis, or at distance
    up to 2 radii. Returns float64 ``(point, radii)``, each ``(n, dim)``."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.2, 1, (n, dim))
    ecc = 10 ** rng.uniform(-3, 0, (n,))
    r[:, -1] = r[:, 0] * ecc
    perm = rng.permuted(np.tile(np.arange(dim), (n, 1)), axis=1)
    r = np.take_along_axis(r, perm, 1)
    kind = rng.integers(0, 5, n)
    d = rng.normal(size=(n, dim))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    scale = np.where(kind == 0, 10 ** rng.uniform(3, 12, n),
                     np.where(kind == 1, 1 + 10 ** rng.uniform(-15, -3, n), rng.uniform(1, 3, n)))
    # scale a boundary point (not the direction) so "near the boundary" means it
    on = d / np.sqrt(np.sum((d / r) ** 2, 1, keepdims=True))
    p = on * scale[:, None]
    ax = rng.integers(0, dim, n)
    is_ax = np.arange(dim)[None, :] == ax[:, None]
    m = kind == 2
    p[m] = np.where(is_ax[m], np.sign(p[m]) * r[m] * rng.uniform(0.5, 3, (m.sum(), 1)),
                    p[m] * 10 ** rng.uniform(-16, -4, (m.sum(), 1)))
    m = kind == 3
    p[m] = np.where(is_ax[m], np.sign(p[m]) * r[m] * rng.uniform(0, 3, (m.sum(), 1)), 0.0)
    return p, r


def flat_set(n: int, dim: int, seed: int = 0, min_ratio: float = 1e-3):
    """Flat ellipses / ellipsoids, the slow case of the Newton iteration: one radius (random axis)
    a ratio ``min_ratio``–1 (log-uniform) of the largest, the others in [0.2, 1]. Half the points
    uniform in the ball of radius 1.5·max(r) (what a random rotation's quaternion vector is to a
    limit with one small angle); half over the flat face next to the rim: along the small axis
    1–10^4 of its radius, in the others a point of the rim scaled by 1 ± (1e-6–1e-1). There the
    root t* lies up to ~10^4 times the start lo, and the steps from lo gain a factor ~1.5 each
    until they near it (jaxlimits/_projection.py). Returns float64 ``(point, radii)``, each ``(n, dim)``."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.2, 1, (n, dim))
    small = rng.integers(0, dim, n)
    r[np.arange(n), small] = r.max(1) * 10 ** rng.uniform(np.log10(min_ratio), 0, n)
    rmax = r.max(1)
    d = rng.normal(size=(n, dim))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * (1.5 * rmax * rng.uniform(0, 1, n) ** (1 / dim))[:, None]
    rim = rng.uniform(size=n) < 0.5
    big = np.arange(dim)[None, :] != small[:, None]
    e = np.where(big, d, 0.0)
    e /= np.sqrt(np.sum((e / r) ** 2, 1, keepdims=True))  # on the rim: the boundary of the section
    e *= 1 + np.where(rng.uniform(size=(n, 1)) < 0.5, 1, -1) * 10 ** rng.uniform(-6, -1, (n, 1))
    up = np.sign(d) * r * 10 ** rng.uniform(0, 4, (n, 1))
    p[rim] = np.where(big[rim], e[rim], up[rim])
    return p, r


def well_set(n: int, dim: int, seed: int = 0):
    """Well-conditioned problems: radii in [0.2, 1], points within distance 1 of the ellipse."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.2, 1, (n, dim))
    d = rng.normal(size=(n, dim))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    on = d / np.sqrt(np.sum((d / r) ** 2, 1, keepdims=True))
    return on + d * rng.uniform(-0.1, 1, (n, 1)), r


def degenerate_set(dim: int, dtype=np.float64):
    """Explicit degenerate problems: centre, on each axis inside/outside/at the vertex, ±0.0,
    circles and near circles, b/a = 1e-3 both ways, far points (1e3–1e12 radii; float32 also
    1e19), boundary points and one ulp either side, radii from 1e-4 to π."""
    radii_list = [np.ones(dim), np.full(dim, 1e-4), np.full(dim, np.pi), np.array([1.0, 1e-3, 0.5][:dim]),
                  np.array([1e-3, 1.0, 0.7][:dim]), np.array([1.0, 1.0 + 1e-7, 1.0][:dim]),
                  np.array([np.pi, 1e-4, 1.0][:dim]), np.array([0.3, 0.2, 0.1][:dim])]
    pts, rads = [], []
    rng = np.random.default_rng(5)
    far = [1e3, 1e6, 1e9, 1e12] + ([1e19] if np.dtype(dtype) == np.float32 else [])
    for r in radii_list:
        cand = [np.zeros(dim), -np.zeros(dim)]
        for i in range(dim):
            e = np.eye(dim)[i]
            for s in (0.0, 0.5, 1.0, 1.5, 3.0, -0.5, -2.0):
                cand.append(s * r[i] * e)
            for minor in (1e-300, 1e-16, 1e-8):
                v = 1.7 * r[i] * e + minor * r * (1 - e)
                cand.append(v)
                cand.append(-v)
        for f in far:
            for _ in range(4):
                d = rng.normal(size=dim)
                cand.append(f * np.max(r) * d / np.linalg.norm(d))
            cand.append(f * r[0] * np.eye(dim)[0])
        for _ in range(6):
            d = rng.normal(size=dim)
            on = (d / np.sqrt(np.sum((d / r) ** 2))).astype(dtype)
            cand += [on.astype(np.float64), np.nextafter(on, 2 * on).astype(np.float64),
                     np.nextafter(on, 0 * on).astype(np.float64)]
        for c in cand:
            sgn = rng.choice([-1.0, 1.0], size=dim)  # all quadrants
            for s in (np.ones(dim), sgn):
                pts.append(c * s)
                rads.append(r)
    return np.array(pts), np.array(rads)


# ---- rotation samplers ----

def random_quats(n: int, seed: int = 0) -> np.ndarray:
    """Uniform random unit quaternions (w, x, y, z), float64, random signs."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _axes(rng, n):
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def near_pi_quats(n: int, seed: int = 0) -> np.ndarray:
    """Unit rotations by π - d, d log-uniform in [3e-3, 0.5] (w = sin(d/2) >= 1.5e-3, above the
    4·sqrt(eps) where float32 clamps also try -v), random axes, canonical, float64."""
    rng = np.random.default_rng(seed)
    ax = _axes(rng, n)
    ang = np.pi - 10 ** rng.uniform(-2.5, -0.3, (n, 1))
    return np.concatenate([np.cos(ang / 2), np.sin(ang / 2) * ax], 1)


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


# ---- random limits ----

KINDS = ["hinge", "euler", "cylinder", "ellipsoid", "hull", "swinghull"] + [
    f"swing-{s}-{o}" for s in ("qvec", "expmap", "mrp") for o in ("swing_twist", "twist_swing")]


def make_limit(kind: str, rng: np.random.Generator):
    """A random limit of the given kind (ranges inside the validated ones)."""
    lo = rng.uniform(-PI, PI * 0.5)
    hi = rng.uniform(lo, PI)
    a1, a2 = rng.uniform(0.05, PI, 2)
    if kind == "hinge":
        return jl.Hinge(lo, hi, axis=rng.choice(["x", "y", "z"]))
    if kind == "euler":
        seq = rng.choice(["XYZ", "zyx", "ZXZ", "yxy"])
        proper = seq[0].lower() == seq[2].lower()
        mlo, mhi = (0.0, PI) if proper else (-PI / 2, PI / 2)
        m = np.sort(rng.uniform(mlo, mhi, 2))
        o = np.sort(rng.uniform(-PI, PI, (2, 2)), axis=1)
        return jl.EulerBox([o[0, 0], m[0], o[1, 0]], [o[0, 1], m[1], o[1, 1]], seq=str(seq))
    if kind.startswith("swing-"):
        _, space, order = kind.split("-")
        swing = (a1, (a2, rng.uniform(0.05, PI))) if rng.uniform() < 0.5 else (a1, a2)
        frame = None
        if rng.uniform() < 0.3:
            frame = random_quats(1, seed=int(rng.integers(1 << 30)))[0]
        return jl.SwingTwist((lo, hi), swing, twist_axis=str(rng.choice(["x", "y", "z"])), space=space,
                             order=order, frame=frame)
    if kind == "cylinder":
        return jl.EllipticCylinder((lo, hi), (a1, a2), twist_axis=str(rng.choice(["x", "y", "z"])))
    if kind == "ellipsoid":
        return jl.Ellipsoid(rng.uniform(0.05, PI, 3))
    if kind in ("hull", "swinghull"):
        # rotations scattered around a random centre, spread from 0.05 rad up to π (n in 1..32;
        # small n gives point / segment / flat hulls)
        n = int(rng.choice([1, 2, 3, 4, 8, 32]))
        centre = random_quats(1, seed=int(rng.integers(1 << 30)))[0]
        spread = rng.uniform(0.05, PI)
        axis = rng.normal(size=(n, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        ang = spread * rng.uniform(0, 1, (n, 1))
        d = np.concatenate([np.cos(ang / 2), np.sin(ang / 2) * axis], 1)
        w0, v0 = centre[0], centre[1:]
        pts = np.concatenate([w0 * d[:, :1] - d[:, 1:] @ v0[:, None],
                              w0 * d[:, 1:] + d[:, :1] * v0 + np.cross(v0, d[:, 1:])], 1)
        if kind == "hull":
            return jl.ConvexHull(pts)
        return jl.SwingHull((lo, hi), pts, twist_axis=str(rng.choice(["x", "y", "z"])),
                            space=str(rng.choice(["qvec", "expmap", "mrp"])),
                            order=str(rng.choice(["swing_twist", "twist_swing"])))
    raise ValueError(kind)


# ---- convex hulls (GJK) ----

HULL_KINDS = ("well", "flat", "needle", "near_coplanar", "coincident", "collinear", "coplanar")


def random_hull(rng: np.random.Generator, dim: int, kind: str, n: int | None = None) -> np.ndarray:
    """Vertices ``(n, dim)`` of a random hull (n in 4..64), well- or ill-conditioned.

    ``well``: Gaussian cloud, random scale; ``flat``: one axis squeezed by 1e-6 (3D; 2D: 1e-4);
    ``needle``: all but one axis squeezed by 1e-3; ``near_coplanar``: last axis 1e-9; exactly
    degenerate: ``coincident`` (all equal), ``collinear``, ``coplanar`` (3D; 2D: collinear).
    Randomly rotated and shifted.
    """
    n = int(rng.integers(4, 65)) if n is None else n
    x = rng.normal(size=(n, dim)) * 10 ** rng.uniform(-1, 1)
    if kind == "flat":
        x[:, -1] *= 1e-6 if dim == 3 else 1e-4
    elif kind == "needle":
        x[:, 1:] *= 1e-3
    elif kind == "near_coplanar":
        x[:, -1] *= 1e-9
    elif kind == "coincident":
        x[:] = x[:1]
    elif kind == "collinear":
        x = rng.normal(size=(n, 1)) * rng.normal(size=(1, dim))
    elif kind == "coplanar":
        if dim == 3:
            x[:, -1] = 0
        else:
            x = rng.normal(size=(n, 1)) * rng.normal(size=(1, dim))
    elif kind != "well":
        raise ValueError(kind)
    rot, _ = np.linalg.qr(rng.normal(size=(dim, dim)))
    return x @ rot.T + rng.normal(size=dim)


def hull_queries(rng: np.random.Generator, verts: np.ndarray, n_in: int, n_out: int) -> np.ndarray:
    """Queries: convex combinations (inside or on a degenerate hull), and points outside at
    distances 1e-6..1e3 times the hull's size in random directions from its centroid."""
    n, dim = verts.shape
    w = rng.dirichlet(np.full(n, 0.3), n_in)
    inside = w @ verts
    size = max(np.ptp(verts, 0).max(), 1e-3)
    d = rng.normal(size=(n_out, dim))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    far = verts.mean(0) + d * size * 10 ** rng.uniform(-1, 3, (n_out, 1))
    return np.concatenate([inside, far])


def hull_closest_reference(verts: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, float]:
    """Closest point of conv(verts) to p, float64, independent of GJK: non-negative least squares
    (Lawson–Hanson, ``scipy.optimize.nnls``) over the convex-combination weights, the sum-to-one
    constraint as a heavily weighted row, then polished by the exact affine projection of p onto
    the support's affine hull (kept when it lies in the hull, weights >= -1e-9).

    Returns (point, bound): ``bound`` certifies the distance, |p − c| − dist* <= bound, from the
    duality gap g = max_i (x_i − c)·(p − c) >= |p − c|·(|p − c| − dist*), and dist* >= 0:
    bound = min(g / |p − c|, |p − c|).
    """
    from scipy.optimize import nnls

    x = np.asarray(verts, np.float64)
    p = np.asarray(p, np.float64)
    n = len(x)
    scale = max(np.abs(x - p).max(), 1e-300)
    xs, ps = (x - p) / scale, np.zeros_like(p)  # shift and scale: the query at the origin

    def bound(c):
        nc = np.linalg.norm(c)
        return 0.0 if nc == 0 else min(max(((xs - c) @ (ps - c)).max(), 0.0) / nc, nc) * scale

    best, best_b = None, np.inf
    for big in (1e4, 1e7):
        a = np.vstack([xs.T, np.full((1, n), big)])
        lam, _ = nnls(a, np.append(ps, big), maxiter=50 * n)
        cands = [lam @ xs / lam.sum()]
        for thresh in (1e-12, 1e-9, 1e-6, 1e-3):
            support = np.flatnonzero(lam > thresh * lam.max())
            x0 = xs[support[0]]
            e = xs[support[1:]] - x0
            c = x0 + np.linalg.lstsq(e.T, ps - x0, rcond=None)[0] @ e if len(e) else x0
            m = np.vstack([xs[support].T, np.ones(len(support))])
            wts = np.linalg.lstsq(m, np.append(c, 1.0), rcond=None)[0]
            if wts.min() >= -1e-9:
                cands.append(c)
        for c in cands:
            b = bound(c)
            if b < best_b:
                best, best_b = c, b
    return p + scale * best, best_b
