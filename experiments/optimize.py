"""A limit inside an optimizer: which way of using it reaches a constrained minimum.

    python -m experiments.optimize [--quick]

The problem, one joint of an IK or pose fit: orient the joint so that its x axis points at t1
and its y axis at t2 (independent random unit vectors, so a least-squares fit),
``f(q) = |R(q) e_x - t1|² + |R(q) e_y - t2|²``, over the rotations the limit admits. Each of
``N`` problems is solved from ``S`` uniform random starts by the same gradient descent (step
0.02, decayed linearly to 0 over ``K`` steps, q renormalized after each step; float32), with
the limit used in one of four ways (the recipes):

- ``layer``: minimize ``f(limit.clamp(q))``, the clamp as a layer;
- ``layer + mu*violation^2``: plus the squared violation of q itself (``mu = 1``);
- ``layer + mu*violation``: plus the violation itself (an exact penalty, ``mu = 1``);
- ``clamp each step``: projected gradient, ``q <- limit.clamp(q - a * grad f(q))``.

Measured per limit and recipe, on ``c = limit.clamp(q)`` at the end:

- ``not_local_min``: the fraction of runs where an admissible rotation within 0.03 rad of c
  (512 probes ``limit.clamp(c ⊗ exp(d))``, |d| <= 0.03) has f lower by more than 1e-3, so c
  is not a local minimum of the constrained problem;
- ``misses_global``: the fraction of problems whose best start is more than 1e-3 above the
  best known value (the least f over ``M`` admissible rotations, the clamps of uniform ones,
  and over every recipe's results);
- ``median_violation``: the median violation of the final q (how far outside it ends);
- ``nonfinite``: runs with a non-finite value or gradient on the way (expected 0);
- ``seconds``: wall time of the recipe's N·S runs, compile included.

Writes experiments/results/optimize.json and optimize.png. ``--quick``: two limits, fewer
problems, starts, steps and reference rotations (for the tests).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxlimits as jl
from experiments.__main__ import shoulder_limits
from experiments.output import write_results

RECIPES = ("layer", "layer + mu*violation^2", "layer + mu*violation", "clamp each step")
STEP = 0.02  # initial step; decayed linearly to 0
MU = 1.0  # penalty weight (f lies in [0, 8])
PROBE_RADIUS = 0.03  # rad, the neighbourhood of the local-minimum test
TOL = 1e-3  # improvement in f that counts


def limits() -> dict[str, jl.JointLimit]:
    """The demo's shoulder in every representation, and two hulls of 32 measured poses (clamps
    of random rotations by the qvec shoulder, so the hulls lie inside it)."""
    lims = shoulder_limits()
    poses = lims["SwingTwist qvec"].clamp(jax.random.normal(jax.random.PRNGKey(3), (32, 4)))
    lims["ConvexHull"] = jl.ConvexHull(poses)
    lims["SwingHull"] = jl.SwingHull(lims["SwingTwist qvec"].twist, poses)
    return lims


_EX = jnp.array([1.0, 0.0, 0.0])
_EY = jnp.array([0.0, 1.0, 0.0])


def _f(q, t1, t2):
    return jnp.sum((jl.quat_rotate(q, _EX) - t1) ** 2) + jnp.sum((jl.quat_rotate(q, _EY) - t2) ** 2)


def _unit(key, shape):
    x = jax.random.normal(key, shape)
    return x / jnp.linalg.norm(x, axis=-1, keepdims=True)


def _descend(lim, recipe: str, n_steps: int):
    """One run: start q, targets t1, t2 -> (final q, every value and gradient finite)."""

    def loss(q, t1, t2):
        val = _f(lim.clamp(q), t1, t2)
        if recipe == "layer + mu*violation^2":
            val = val + MU * lim.violation(q) ** 2
        elif recipe == "layer + mu*violation":
            val = val + MU * lim.violation(q)
        return val

    def run(q, t1, t2):
        if recipe == "clamp each step":
            q = lim.clamp(q)

        def body(i, carry):
            q, ok = carry
            a = STEP * (1.0 - i / n_steps)
            if recipe == "clamp each step":
                val, g = jax.value_and_grad(_f)(q, t1, t2)
                q_new = lim.clamp(q - a * g)
            else:
                val, g = jax.value_and_grad(loss)(q, t1, t2)
                q_new = q - a * g
                q_new = q_new / jnp.linalg.norm(q_new)
            ok = ok & jnp.isfinite(val) & jnp.all(jnp.isfinite(g)) & jnp.all(jnp.isfinite(q_new))
            return q_new, ok

        return jax.lax.fori_loop(0, n_steps, body, (q, jnp.array(True)))

    return jax.jit(jax.vmap(jax.vmap(run, (0, None, None)), (0, 0, 0)))


def _local_gap(lim, probes):
    """f(c) minus the least f over admissible rotations near c (> 0: c is no local minimum)."""
    dq = jl.expmap_to_quat(probes)

    def gap(c, t1, t2):
        near = lim.clamp(jl.quat_mul(c, dq))
        return _f(c, t1, t2) - jnp.min(jax.vmap(_f, (0, None, None))(near, t1, t2))

    return jax.jit(jax.vmap(jax.vmap(gap, (0, None, None)), (0, 0, 0)))


def study(name, lim, n_problems, n_starts, n_steps, n_ref, seed=0):
    k_t1, k_t2, k_q, k_d, k_r, k_ref = jax.random.split(jax.random.PRNGKey(seed), 6)
    t1, t2 = _unit(k_t1, (n_problems, 3)), _unit(k_t2, (n_problems, 3))
    q0 = _unit(k_q, (n_problems, n_starts, 4))
    d = _unit(k_d, (512, 3)) * jax.random.uniform(k_r, (512, 1), maxval=PROBE_RADIUS)
    ref_c = lim.clamp(_unit(k_ref, (n_ref, 4)))
    ref = jax.jit(jax.vmap(lambda a, b: jnp.min(jax.vmap(_f, (0, None, None))(ref_c, a, b))))(t1, t2)
    gap_fn = _local_gap(lim, d)
    f_all = jax.jit(jax.vmap(jax.vmap(_f, (0, None, None))))
    out = {}
    for recipe in RECIPES:
        t0 = time.perf_counter()
        q, ok = jax.block_until_ready(_descend(lim, recipe, n_steps)(q0, t1, t2))
        seconds = time.perf_counter() - t0
        c = lim.clamp(q)
        out[recipe] = dict(f=f_all(c, t1, t2), gap=gap_fn(c, t1, t2), viol=lim.violation(q), ok=ok,
                           seconds=seconds)
    best_known = jnp.minimum(ref, jnp.min(jnp.stack([r["f"].min(1) for r in out.values()]), 0))
    rows = []
    for recipe, r in out.items():
        rows.append({
            "limit": name,
            "recipe": recipe,
            "not_local_min": float(jnp.mean(r["gap"] > TOL)),
            "misses_global": float(jnp.mean(r["f"].min(1) - best_known > TOL)),
            "median_violation": float(jnp.median(r["viol"])),
            "nonfinite": int(jnp.sum(~r["ok"])),
            "seconds": r["seconds"],
        })
    return rows


def _draw(plt, rows):
    names = list(dict.fromkeys(r["limit"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    width = 0.8 / len(RECIPES)
    y = np.arange(len(names))
    for ax, key, title in zip(axes, ("not_local_min", "misses_global"),
                              ("runs not at a local minimum", "problems missing the best known value")):
        for j, recipe in enumerate(RECIPES):
            vals = [next(r[key] for r in rows if r["limit"] == n and r["recipe"] == recipe) for n in names]
            ax.barh(y + (j - (len(RECIPES) - 1) / 2) * width, vals, width, label=recipe)
        ax.set_yticks(y, names)
        ax.set_xlim(0, 1)
        ax.set_xlabel("fraction")
        ax.set_title(title)
    axes[0].invert_yaxis()  # shared: the first limit and recipe on top, in both panels
    for ax in axes:  # one legend under each panel (one of four columns is wider than a panel)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=8)
    return fig


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="two limits, small sizes (for tests)")
    args = ap.parse_args(argv)
    if args.quick:
        n_problems, n_starts, n_steps, n_ref = 32, 2, 600, 20_000
        names = ("SwingTwist qvec", "Ellipsoid")
    else:
        n_problems, n_starts, n_steps, n_ref = 256, 4, 3000, 200_000
        names = None
    lims = limits()
    rows = []
    print(f"{n_problems} problems x {n_starts} starts, {n_steps} steps, float32, {jax.devices()[0].device_kind}")
    print(f"{'limit':<18} {'recipe':<24} {'not local min':>13} {'misses global':>13} {'median viol':>11} "
          f"{'nonfinite':>9} {'s':>6}")
    for name, lim in lims.items():
        if names is not None and name not in names:
            continue
        for r in study(name, lim, n_problems, n_starts, n_steps, n_ref):
            rows.append(r)
            print(f"{r['limit']:<18} {r['recipe']:<24} {r['not_local_min']:>13.3f} {r['misses_global']:>13.3f} "
                  f"{r['median_violation']:>11.2e} {r['nonfinite']:>9} {r['seconds']:>6.1f}", flush=True)
    res = {"problems": n_problems, "starts": n_starts, "steps": n_steps, "reference_rotations": n_ref,
           "step": STEP, "mu": MU, "probe_radius": PROBE_RADIUS, "tol": TOL, "rows": rows,
           "quick": args.quick}
    write_results("optimize_quick" if args.quick else "optimize", res, lambda plt: _draw(plt, rows))
    return res


if __name__ == "__main__":
    main()
