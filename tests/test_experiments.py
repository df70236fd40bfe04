"""The experiments run end to end in --quick mode and write their results."""

import json
import os

import numpy as np
import pytest

import jaxlimits as jl
from experiments import __main__ as demo
from experiments import accuracy, bench, bench_convex, bench_projection, optimize
from experiments.output import RESULTS
from jaxlimits._projection import _FIRST


def test_demo_quick():
    rows = demo.main(["--quick"])
    assert len(rows) == 8
    for r in rows:
        assert r["grad_finite"]
        assert r["max_violation_after_clamp_deg"] <= 0.5  # float32; qvec near π resolves to ~sqrt(eps)
        assert 0 <= r["inside_fraction"] <= 1
    assert os.path.exists(os.path.join(RESULTS, "demo_quick.json"))


def test_accuracy_quick():
    maps, lims, narrow = accuracy.main(["--quick"])
    assert [r["dtype"] for r in maps] == ["float32", "float64"]
    for r in maps:
        tol = 1e-5 if r["dtype"] == "float32" else 1e-13
        for k in ("expmap", "mrp", "quat_mul", "angle", "euler_angles_unique (24 seqs)", "roundtrip_mrp"):
            assert r[k] <= tol, (r["dtype"], k)
    assert len(lims) == 4
    for r in lims:
        assert r["nonfinite_grad_q"] == 0 and r["nonfinite_grad_limit"] == 0
        assert r["max_violation_of_clamp"] <= (1e-5 if r["dtype"] == "float32" else 1e-12)
    assert {r["dtype"] for r in narrow} == {"bfloat16", "float16"}
    for r in narrow:
        assert r["out_dtype"] == r["grad_dtype"] == r["dtype"]
        assert r["max_err_vs_float32"] <= 2 * r["half_eps"] and r["nonfinite_grad_q"] == 0
    with open(os.path.join(RESULTS, "accuracy_quick.json")) as f:
        assert set(json.load(f)) == {"maps", "limits", "narrow"}


def test_bench_projection_quick():
    res = bench_projection.main(["--quick"])
    assert len(res["rows"]) == 4
    for r in res["rows"]:
        tol = 2e-6 if r["dtype"] == "float32" else 1e-12
        assert r["max_err_over_rmax"] <= tol
        assert r["max_F_of_c"] <= 10 * np.finfo(r["dtype"]).eps
        assert r["max_residual_rad"] <= (1e-4 if r["dtype"] == "float32" else 1e-10)
        assert r["ns_fwd"] > 0 and r["optx_ns_fwd"] > 0
        # flatter shapes: errors at the default count and four more steps; the iteration is
        # monotone, so more steps are never worse (to rounding)
        assert set(r["flatter_err_by_steps"]) == {"0.0001", "1e-06"}
        for e in r["flatter_err_by_steps"].values():
            errs = list(e.values())
            assert len(errs) == 5 and np.all(np.isfinite(errs)) and errs[-1] <= max(errs[0], 2 * tol)
    # the warm start on smooth paths: every dimension and dtype, its error and timings by step count;
    # (40 frames per two turns in --quick, so a few steps are far from converged there)
    assert [(w["dim"], w["dtype"]) for w in res["warm"]] == [(d, t) for d in (2, 3) for t in ("float32", "float64")]
    for w in res["warm"]:
        assert w["cold_err_over_rmax"] <= (2e-6 if w["dtype"] == "float32" else 1e-12)
        assert min(w["ns_cold_one_call"], w["ns_cold_scan"]) > 0
        for key in ("warm_err_over_rmax_by_steps", "warm_scan_err_over_rmax_by_steps", "ns_warm_one_call_by_steps",
                    "ns_warm_scan_by_steps"):
            assert list(w[key]) == [1, 4] and all(np.isfinite(v) and v >= 0 for v in w[key].values())
        e = list(w["warm_err_over_rmax_by_steps"].values())
        assert e[-1] <= e[0]  # more steps per frame, closer
    with open(os.path.join(RESULTS, "bench_projection_quick.json")) as f:
        assert json.load(f)["quick"] is True


def test_optimize_quick():
    res = optimize.main(["--quick"])
    rows = {(r["limit"], r["recipe"]): r for r in res["rows"]}
    assert set(rows) == {(n, r) for n in ("SwingTwist qvec", "Ellipsoid") for r in optimize.RECIPES}
    runs = res["problems"] * res["starts"]
    for r in rows.values():
        assert r["nonfinite"] == 0 and r["seconds"] > 0
        assert 0 <= r["not_local_min"] <= 1 and 0 <= r["misses_global"] <= 1
    # what the README says of the recipes, on the quick sizes: the exact penalty ends at local
    # minima, on the limit; the layer alone stops at more points that are none (q outside, where
    # the clamp's derivative drops the directions back inside); a clamp after each step at most
    for name in ("SwingTwist qvec", "Ellipsoid"):
        exact, layer, pgd = (rows[(name, r)] for r in ("layer + mu*violation", "layer", "clamp each step"))
        assert exact["not_local_min"] <= 4 / runs and exact["median_violation"] <= 1e-3  # seeds 0-3: 1/64, 7e-5
        assert layer["not_local_min"] > exact["not_local_min"] and layer["median_violation"] > 0.1
        assert pgd["not_local_min"] > layer["not_local_min"]
    assert os.path.exists(os.path.join(RESULTS, "optimize_quick.json"))


def test_bench_convex_quick():
    res = bench_convex.main(["--quick"])
    for r in res["accuracy"]:
        assert r["finite"]
        assert r["max_dist_err"] <= (1e-5 if r["dtype"] == "float32" else 1e-9)
        assert r["at_cap"] == 0
    assert all(r["fwd_ns_per_query"] > 0 for r in res["throughput"])
    assert os.path.exists(os.path.join(RESULTS, "bench_convex_quick.json"))


def test_bench_quick():
    res = bench.main(["--quick"])
    assert {r["limit"] for r in res["rows"]} == {"SwingTwist qvec swing_twist"}
    assert len(res["rows"]) == 4 and len(res["compile_latency"]) == 2  # n = 1, 1000; float32, float64
    for r in res["rows"]:
        assert r["vjp_nan"] == 0
        assert r["clamp_ns"] > 0 and r["floor_ns"] > 0
        if r["n"] == 1000:  # the largest quick size: memory figures; a clamp moves more than the floor
            assert r["xla_bytes_over_floor"] > 1 and r["peak_over_input"] > 1
        if r["n"] == 1:
            assert 0 < r["clamp_flops"] < r["vjp_flops"]
    for a in res["numpy"]["agreement"]:
        assert a["max_abs_diff_vs_numpy"] <= (1e-5 if a["dtype"] == "float32" else 1e-12)
    # the straightforward JAX clamp is the same clamp (float32 rounding), timed beside the library's
    sf = res["straightforward_jax"]
    assert sf["max_abs_diff_vs_library"] <= 1e-5
    assert min(sf["floor_ns"], sf["library_ns"], sf["straightforward_ns"], sf["straightforward_no_newton_ns"]) > 0
    assert len(res["scaling_n"]) == 2 and [r["joints"] for r in res["scaling_joints"]][-1] == "per rotation"
    assert len(res["scaling_joints"]) == 3
    assert all(r["ns_per_rotation"] > 0 and r["one_limit_ns_per_rotation"] > 0 for r in res["scaling_joints"])
    for lr in res["compile_latency"]:
        assert lr["latency_us_sync_dispatch"] > 0 and lr["flops_n1"] > 0
        assert 0 < lr["compile_s_fresh_process"] < 60
        # what the compile follows: distinct kernels among the fusions, each of a few instructions
        assert 0 < lr["distinct_kernels"] <= lr["fusions"] < lr["kernel_instructions"]
        assert lr["latency_us_limit_as_argument"] > 0 and lr["latency_us_sync_dispatch_limit_as_argument"] > 0
    # the same rows, measured in a process with glibc's mmap off and in one with its huge pages
    for nm in (res["float32_no_mmap"], res["float32_hugetlb"]):
        assert [r["limit"] for r in nm] == ["SwingTwist qvec swing_twist"]
        assert all(r["n"] == 1000 and r["dtype"] == "float32" and r["vjp_nan"] == 0 and r["clamp_ns"] > 0
                   for r in nm)
    # the latencies again with XLA's small-loop threshold raised: the option reached that process
    # (a probe loop of ~16 KB is hoisted there, not by default), and there the call compiled
    # with and without the hoisting pass agrees to rounding
    assert res["small_loop_probe_hoisted"] == {"default": False, "small_loops": True}
    for lr in res["compile_latency"]:
        sm = lr["small_loops"]
        assert sm["max_abs_diff"] <= (1e-6 if lr["dtype"] == "float32" else 1e-14)
        assert sm["small_calls_not_hoisted"] == 0 and sm["small_calls"] >= lr["small_calls"]
        assert min(sm["latency_us"], sm["latency_us_hoisted"], sm["latency_us_not_hoisted"], sm["compile_s"]) > 0
    # jax.profiler kernel profiles of that row in each allocator's process: the floor is one kernel
    # reading and writing the (n, 4) float32 array; the clamp's Newton loop body runs once per step
    for pr in res["kernel_profile"].values():
        assert pr["limit"] == "SwingTwist qvec swing_twist" and pr["dtype"] == "float32"
        fl, cl, vj = pr["floor"], pr["clamp"], pr["clamp+VJP"]
        assert fl["kernels"] == len(fl["rows"]) == 1 and fl["bytes_per_rotation"] == 32
        assert 1 < cl["kernels"] < vj["kernels"] and cl["kernels_in_loops"] >= 1
        # the 2D Newton iteration: a loop of two max-of-transforms steps (5 divides and 3 square
        # roots each: three transforms), then a loop of H steps (3 and 1)
        steps, first = jl.default_steps(2, np.float32), _FIRST[2]
        assert {first, steps - first} <= {r["runs"] for r in cl["rows"] if r["in_loop"]}
        # operations per rotation from the HLO: the floor's 4 multiplies; the clamp's Newton
        # steps, and more besides
        assert fl["ops_per_rotation"] == {"divide": 0, "sqrt": 0, "transcendental": 0, "other": 4}
        assert cl["ops_per_rotation"]["divide"] > 5 * first + 3 * (steps - first)
        assert cl["ops_per_rotation"]["sqrt"] > 3 * first + (steps - first)
        assert vj["ops_per_rotation"]["other"] > cl["ops_per_rotation"]["other"] > 0
        for p in (fl, cl, vj):
            assert p["rows"] and all(r["ns"] > 0 and r["runs"] >= 1 for r in p["rows"])
            assert p["kernel_ns"] == pytest.approx(sum(r["ns"] for r in p["rows"])) and p["wall_ns"] > 0
    ref = res["dispatch_reference"]
    assert ref["x*2"]["flops"] < 1000 < ref["sin(x@M)"]["flops"]
    # vmap over rotations against the batch call: same values, both timed, a peak measured
    assert [(r["limit"], r["dtype"]) for r in res["vmap"]] == [("SwingTwist qvec swing_twist", d)
                                                                for d in ("float32", "float64")]
    for r in res["vmap"]:
        assert r["vmap_matches_batch"] and r["n"] == 1000 and r["vmap_peak_over_input"] > 1
        assert min(r["batch_ns"], r["vmap_ns"], r["batch_vjp_ns"], r["vmap_vjp_ns"]) > 0
    assert all(v["latency_us"] > 0 and v["latency_us_sync_dispatch"] > 0 for v in ref.values())
