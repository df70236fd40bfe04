"""GJK convex projection: accuracy against an independent float64 reference (NNLS over the hull's
convex-combination weights) on random hulls, iteration counts, the ellipsoid cross-check, and
throughput.

    python -m experiments.bench_convex [--quick]

Hulls: 4–64 vertices, well-conditioned, flat, needle-like, nearly coplanar, and exactly
degenerate (coincident, collinear, coplanar); queries inside (convex combinations), on the
boundary (the reference's closest points of outside queries) and outside (1e-1..1e3 hull sizes
away). Errors are |d_gjk − d_ref| and |c_gjk − c_ref|, divided by the problem's scale
max(1, max|x_i − p|). Prints a table, writes experiments/results/bench_convex.json and
bench_convex.png (iterations histogram).
"""

from __future__ import annotations

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxlimits as jl  # noqa: E402
from experiments.output import write_results  # noqa: E402
from experiments.problems import HULL_KINDS, hull_closest_reference, hull_queries, random_hull  # noqa: E402
from experiments.timing import best_time, progress  # noqa: E402

N_MAX = 64
DEGENERATE = ("coincident", "collinear", "coplanar")


def make_problems(n_hulls: int, dim: int, seed: int):
    """Padded vertices (H, 64, dim), queries (H, Q, dim), kinds, query types, references."""
    rng = np.random.default_rng(seed)
    verts, queries, kinds, refs, bounds = [], [], [], [], []
    n_in, n_out = 3, 3
    for h in range(n_hulls):
        kind = HULL_KINDS[h % len(HULL_KINDS)]
        v = random_hull(rng, dim, kind)
        q = hull_queries(rng, v, n_in, n_out)
        r = [hull_closest_reference(v, x) for x in q]
        on = np.stack([c for c, _ in r[n_in:]])  # closest points of the outside queries: on the boundary
        q = np.concatenate([q, on])
        r += [(x, 0.0) for x in on]
        pad = np.concatenate([v, np.repeat(v[:1], N_MAX - len(v), 0)])
        verts.append(pad)
        queries.append(q)
        kinds.append(kind)
        refs.append(np.stack([c for c, _ in r]))
        bounds.append(np.array([b for _, b in r]))
        if (h + 1) % max(1, n_hulls // 10) == 0:
            progress(f"reference dim={dim}: {h + 1}/{n_hulls} hulls")
    qtype = np.array(["inside"] * n_in + ["outside"] * n_out + ["on"] * n_out)
    return np.stack(verts), np.stack(queries), np.array(kinds), qtype, np.stack(refs), np.stack(bounds)


@jax.jit
def _solve(verts, queries):
    def one(v, q):
        return jl.project_convex(q, jl.Polytope(v), return_info=True)

    return jax.vmap(one)(verts, queries)


def accuracy(n_hulls: int, dim: int, seed: int = 0):
    verts, queries, kinds, qtype, refs, bounds = make_problems(n_hulls, dim, seed)
    rows = []
    for dtype in (np.float32, np.float64):
        # the reference is recomputed on the rounded inputs for float32 (its own problem)
        v = verts.astype(dtype).astype(np.float64)
        q = queries.astype(dtype).astype(np.float64)
        if dtype == np.float32:
            progress(f"float32 reference dim={dim}")
            ref = np.empty_like(refs)
            bnd = np.empty_like(bounds)
            for h in range(n_hulls):
                for j in range(q.shape[1]):
                    ref[h, j], bnd[h, j] = hull_closest_reference(v[h], q[h, j])
        else:
            ref, bnd = refs, bounds
        c, info = _solve(jnp.asarray(v, dtype), jnp.asarray(q, dtype))
        c = np.asarray(c, np.float64)
        scale = np.maximum(1.0, np.abs(v[:, None, :, :] - q[:, :, None, :]).max((-1, -2)))
        d_ref = np.linalg.norm(q - ref, axis=-1)
        d_err = np.abs(np.asarray(info.distance, np.float64) - d_ref) / scale
        c_err = np.linalg.norm(c - ref, axis=-1) / scale
        it = np.asarray(info.iterations)
        finite = bool(np.isfinite(c).all())
        for kind in list(HULL_KINDS) + ["all"]:
            for qt in ("inside", "on", "outside", "all"):
                m = np.ones(c.shape[:2], bool)
                if kind != "all":
                    m &= (kinds == kind)[:, None]
                if qt != "all":
                    m &= (qtype == qt)[None, :]
                if not m.any():
                    continue
                rows.append({
                    "dim": dim, "dtype": np.dtype(dtype).name, "hulls": kind, "queries": qt, "n": int(m.sum()),
                    "max_dist_err": float(d_err[m].max()), "max_point_err": float(c_err[m].max()),
                    "ref_bound": float((bnd[m] / scale[m]).max()),
                    "iters_mean": float(it[m].mean()), "iters_max": int(it[m].max()),
                    "at_cap": int((it[m] >= jl._gjk.DEFAULT_MAX_ITERS).sum()),
                    "not_converged": int((~np.asarray(info.converged)[m]).sum()),
                    "finite": finite,
                })
        progress(f"gjk dim={dim} {np.dtype(dtype).name}: done")
    return rows, it


def ellipsoid_check(n: int, n_shapes: int, seed: int = 1):
    """EllipsoidShape through GJK (+ Newton finish) vs project_ellipsoid / project_ellipse:
    values on n points per shape, Jacobians w.r.t. the point on 200."""
    rng = np.random.default_rng(seed)
    rows = []
    for dim in (2, 3):
        ref_fn = jl.project_ellipse if dim == 2 else jl.project_ellipsoid

        @jax.jit
        def both(p, r):
            c, info = jl.project_convex(p, jl.EllipsoidShape(r), max_iters=256, return_info=True)
            ja = jax.vmap(jax.jacrev(lambda x: jl.project_convex(x, jl.EllipsoidShape(r), max_iters=256)))(p[:200])
            jb = jax.vmap(jax.jacrev(lambda x: ref_fn(x, r)))(p[:200])
            return c, ref_fn(p, r), info.iterations, ja, jb

        for dtype in (np.float32, np.float64):
            errs, jerrs, its = [], [], []
            for _ in range(n_shapes):
                r = rng.uniform(0.2, 1.0, dim)
                p = rng.normal(size=(n, dim)) * rng.uniform(0.3, 5, (n, 1))
                c, ref, it, ja, jb = both(jnp.asarray(p, dtype), jnp.asarray(r, dtype))
                errs.append(float(jnp.abs(c - ref).max()))
                jerrs.append(float(jnp.abs(ja - jb).max()))
                its.append(np.asarray(it))
            its = np.concatenate(its)
            rows.append({"dim": dim, "dtype": np.dtype(dtype).name, "n": n_shapes * n, "max_point_err": max(errs),
                         "max_jacobian_err": max(jerrs), "iters_mean": float(its.mean()), "iters_max": int(its.max())})
    return rows


def throughput(n: int, n_verts: int = 32, seed: int = 2):
    rng = np.random.default_rng(seed)
    rows = []
    v = rng.normal(size=(n_verts, 3))
    q = rng.normal(size=(n, 3)) * 2
    for dtype in (np.float32, np.float64):
        vj, qj = jnp.asarray(v, dtype), jnp.asarray(q, dtype)
        fwd = jax.jit(lambda x, vv: jl.project_convex(x, jl.Polytope(vv)))
        grad = jax.jit(jax.grad(lambda x, vv: jnp.sum(jl.project_convex(x, jl.Polytope(vv)) ** 2), argnums=(0, 1)))
        tf, tg = best_time(fwd, qj, vj), best_time(grad, qj, vj)
        rows.append({"dtype": np.dtype(dtype).name, "queries": n, "vertices": n_verts,
                     "fwd_ns_per_query": tf / n * 1e9, "fwd_vjp_ns_per_query": tg / n * 1e9})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    n_hulls = 7 if args.quick else 10_000
    acc, its = [], {}
    for dim in (3, 2):
        rows, it = accuracy(n_hulls, dim)
        acc += rows
        its[dim] = it
    ell = [] if args.quick else ellipsoid_check(5000, 8)  # quick: tests/test_gjk.py checks this route
    thr = throughput(200 if args.quick else 100_000)

    print(f"\nGJK vs NNLS reference, {n_hulls} hulls per dim, 9 queries each (errors / scale)")
    print(f"{'dim':>3} {'dtype':>7} {'hulls':>13} {'queries':>7} {'n':>6} {'dist err':>9} {'point err':>9} "
          f"{'ref bnd':>8} {'it mean':>7} {'max':>4} {'cap':>4}")
    for r in acc:
        if r["queries"] == "all" or r["hulls"] == "all":
            print(f"{r['dim']:>3} {r['dtype']:>7} {r['hulls']:>13} {r['queries']:>7} {r['n']:>6} "
                  f"{r['max_dist_err']:9.1e} {r['max_point_err']:9.1e} {r['ref_bound']:8.1e} "
                  f"{r['iters_mean']:7.2f} {r['iters_max']:>4} {r['at_cap']:>4}")
    print("\nEllipsoidShape by GJK vs project_ellipsoid / project_ellipse")
    for r in ell:
        print(f"  dim {r['dim']} {r['dtype']:>7}: point err {r['max_point_err']:.1e}, jacobian err "
              f"{r['max_jacobian_err']:.1e}, iterations mean/max {r['iters_mean']:.1f}/{r['iters_max']}")
    print("\nThroughput, 32-vertex hull (3D)")
    for r in thr:
        print(f"  {r['dtype']:>7}: {r['queries']} queries, fwd {r['fwd_ns_per_query']:.0f} ns/query, "
              f"fwd+VJP {r['fwd_vjp_ns_per_query']:.0f} ns/query")

    out = {"accuracy": acc, "ellipsoid": ell, "throughput": thr, "hulls_per_dim": n_hulls}

    def draw(plt):
        fig, ax = plt.subplots(figsize=(5, 3.2))
        for dim, it in its.items():
            ax.hist(it.ravel(), bins=np.arange(0, it.max() + 2) - 0.5, alpha=0.6, label=f"{dim}D, float64")
        ax.set_xlabel("GJK iterations")
        ax.set_ylabel("queries")
        ax.set_yscale("log")
        ax.legend()
        return fig

    write_results("bench_convex_quick" if args.quick else "bench_convex", out, draw)
    return out


if __name__ == "__main__":
    main()
