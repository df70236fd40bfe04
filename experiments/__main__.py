"""The main job: clamp random rotations against a shoulder-like limit and print a table.

    python -m experiments [--quick] [--n N]

Writes experiments/results/demo.json. Later studies live beside it (bench_projection, ...).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

import jaxlimits as jl
from experiments.output import write_results


def shoulder_limits() -> dict[str, jl.JointLimit]:
    """A shoulder-like limit in every representation: twist about the arm (x) -60°..90°, swing
    up to 100° about y (forward/back) and 70° about z (up/down); Euler box for comparison."""
    return {
        "SwingTwist qvec": jl.SwingTwist.from_degrees((-60, 90), (100, 70)),
        "SwingTwist expmap": jl.SwingTwist.from_degrees((-60, 90), (100, 70), space="expmap"),
        "SwingTwist mrp": jl.SwingTwist.from_degrees((-60, 90), (100, 70), space="mrp"),
        "SwingTwist asym": jl.SwingTwist.from_degrees((-60, 90), ((30, 100), 70)),
        "EllipticCylinder": jl.EllipticCylinder.from_degrees((-60, 90), (100, 70)),
        "Ellipsoid": jl.Ellipsoid.from_degrees((150, 100, 70)),
        "EulerBox XYZ": jl.EulerBox.from_degrees([-60, -80, -70], [90, 80, 70], "XYZ"),
        "Hinge x": jl.Hinge.from_degrees(-60, 90, "x"),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="small batch (for tests)")
    ap.add_argument("--n", type=int, default=None, help="number of random rotations")
    args = ap.parse_args(argv)
    n = args.n or (1000 if args.quick else 100_000)
    key = jax.random.PRNGKey(0)
    q = jax.random.normal(key, (n, 4), jnp.float32)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)  # uniform on SO(3)
    rows = []
    clamp = jax.jit(lambda lim, x: lim.clamp(x))
    # the violation and its gradient w.r.t. the rotations, from one compiled program
    viol_grad = jax.jit(jax.grad(lambda lim, x: (jnp.sum(v := lim.violation(x)), v), argnums=1, has_aux=True))
    for name, lim in shoulder_limits().items():
        c = clamp(lim, q)
        g, v = jax.block_until_ready(viol_grad(lim, q))  # done before the clamp is timed
        t0 = time.perf_counter()
        jax.block_until_ready(clamp(lim, q))
        dt = time.perf_counter() - t0
        rows.append({
            "limit": name,
            "inside_fraction": float(jnp.mean(v <= 1e-6)),
            "mean_violation_deg": float(jnp.rad2deg(jnp.mean(v))),
            "max_violation_deg": float(jnp.rad2deg(jnp.max(v))),
            "max_violation_after_clamp_deg": float(jnp.rad2deg(jnp.max(viol_grad(lim, c)[1]))),
            "grad_finite": bool(jnp.all(jnp.isfinite(g))),
            "ns_per_rotation": dt / n * 1e9,
        })
    print(f"{n} uniform random rotations, float32, {jax.devices()[0].device_kind}")
    print(f"{'limit':<18} {'inside':>7} {'mean viol°':>10} {'max viol°':>9} {'after clamp°':>12} "
          f"{'grad ok':>7} {'ns/rot':>7}")
    for r in rows:
        print(f"{r['limit']:<18} {r['inside_fraction']:>7.3f} {r['mean_violation_deg']:>10.2f} "
              f"{r['max_violation_deg']:>9.2f} {r['max_violation_after_clamp_deg']:>12.2e} "
              f"{str(r['grad_finite']):>7} {r['ns_per_rotation']:>7.1f}")
    write_results("demo_quick" if args.quick else "demo", {"n": n, "rows": rows})
    return rows


if __name__ == "__main__":
    main()
