"""Performance of every limit type: ns per rotation for clamp and clamp+VJP, the memory floor,
a NumPy baseline, compile time, latency, peak memory, and scaling.

    python -m experiments.bench [--quick]

All figures come from one run on one machine, side by side:
- per limit type, dtype and batch size (1, 1e2, 1e4, 1e6): ns per rotation of ``jit(clamp)`` and
  of ``jit(vjp of clamp)`` (forward + reverse pass w.r.t. q), their ratio, NaN count in the VJP
  (at n = 1 also XLA's flop estimate of both calls, which decides whether they run inline);
  each the best of 20 (n <= 1e4), 9 (n <= 1e6) or 2 rounds that run the floor, clamp and VJP in turn;
- the floor: an elementwise pass (read (n, 4), write (n, 4): ``q * 1.0001``) on the same array;
- compile time of ``jit(vmap(clamp))`` (in the run, and in a fresh process), single-rotation
  latency (jitted, dispatch included, with the limit baked in and as a jit argument; also with
  ``jax_cpu_enable_async_dispatch=False``, measured in a subprocess, and XLA's flop estimate,
  which decides whether PJRT's CPU client runs the call inline; three reference calls, under
  and over that estimate's limit and the latter with a while loop, give the dispatch cost
  alone); the synchronous latencies and compile times again in a fresh process whose XLA_FLAGS
  raise XLA's small-loop threshold (``SMALL_LOOP_OPTION``: a while loop that touches less runs
  as one compiled function, not kernel by kernel), where each baked-in call is also timed
  against the same call compiled without that hoisting, in alternating rounds; peak memory at
  1e6 from XLA's memory analysis (arguments + outputs + temporaries), as a multiple of the
  input array's size, and the bytes read and written per rotation from XLA's
  cost analysis (a lower bound: it counts each while loop's body once), also over the floor's;
- the float32 rows at the largest size again, in a fresh process with glibc's mmap off and one
  arena (``MALLOC_MMAP_MAX_=0 MALLOC_ARENA_MAX=1``) and in one with huge pages on glibc's
  mappings (``GLIBC_TUNABLES=glibc.malloc.hugetlb=1``), beside the default allocator, which maps
  every block over 32 MB afresh per call and faults it in page by page (see experiments/PERFORMANCE.md), and XLA's
  temporaries per call;
- a kernel profile of the floor, the clamp and clamp+VJP of SwingTwist qvec swing_twist, float32,
  at the largest size, under each of the three allocators: XLA's kernels from the compiled HLO
  and, from a ``jax.profiler`` trace, each kernel's time, runs per call (a loop's trips) and the
  bytes it moves per rotation (operands + result);
- a vectorized float64 NumPy ``SwingTwist.clamp`` (qvec space, swing_twist, x axis: what a user
  writes without the library: swing-twist split, twist clamp, 2D ellipse projection by Newton)
  timed on the same data, and its agreement with the JAX result;
- the same clamp written straightforwardly in JAX (float32, plain Newton, no guards or implicit
  gradient), with 8 Newton steps and with none, against the library's clamp and the floor in
  interleaved rounds: what the forward clamp costs on XLA's CPU backend without the library;
- per limit and dtype at 1e5: ``jit(vmap(clamp))`` (one rotation per example, as solvers are
  written) against ``jit(clamp)`` on the (n, 4) batch, and the same for clamp+VJP, with the
  vmapped clamp's peak memory;
- scaling: time vs batch size 1 .. 1e7 and vs the number of joints per call (a (n, J, 4) array,
  one limit per joint by broadcasting, and one limit for all), and with a limit per rotation.

Prints tables, writes experiments/results/bench.json and bench.png (log-log scaling).
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxlimits as jl  # noqa: E402
from experiments.output import write_results  # noqa: E402
from experiments.problems import random_quats, singular_quats  # noqa: E402
from experiments.timing import best_time, best_times, progress  # noqa: E402

D = np.deg2rad


# --quick (what the tests run): one limit, every code path of the script
_QUICK = ("SwingTwist qvec swing_twist",)


def limits() -> dict[str, jl.JointLimit]:
    """One shoulder-like limit of every type (same ranges as the demo)."""
    pts = random_quats(32, seed=3)
    pts[:, 0] = np.abs(pts[:, 0]) + 1.5
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    out = {"Hinge": jl.Hinge(D(-60), D(90), "x"),
           "EulerBox": jl.EulerBox(D([-60, -80, -70]), D([90, 80, 70]), "XYZ")}
    for space in ("qvec", "expmap", "mrp"):
        for order in ("swing_twist", "twist_swing"):
            out[f"SwingTwist {space} {order}"] = jl.SwingTwist(D((-60, 90)), D((100, 70)), space=space, order=order)
    out["EllipticCylinder"] = jl.EllipticCylinder(D((-60, 90)), D((100, 70)))
    out["Ellipsoid"] = jl.Ellipsoid(D((150, 100, 70)))
    out["ConvexHull (32)"] = jl.ConvexHull(pts)
    out["SwingHull (32)"] = jl.SwingHull(D((-60, 90)), pts)
    return out


def _reps(n):
    # at 1e6 the clamp / VJP ratios need more than 2 rounds: this VM drifts by ±30% between calls;
    # with 5 rounds one lucky clamp round still moved a ratio from 2.3-2.4 (in-process A/B) to 3.0
    return 20 if n <= 10_000 else (9 if n <= 1_000_000 else 2)


def _data(n, dtype, seed=0):
    return jnp.asarray(random_quats(n, seed=seed), dtype)


def _clamp_of(lim, q):
    return lim.clamp(q)


def floor_fn(q):
    return q * 1.0001


def _cost(compiled, key: str) -> float:
    """One figure of XLA's cost analysis of a compiled call ("flops", "bytes accessed"). XLA
    counts a while loop's body once, whatever its trip count, so for the Newton and GJK loops
    both are lower bounds."""
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float((cost or {}).get(key, float("nan")))


def measure(name, lim, n, dtype, detail=False):
    """One row; with ``detail`` (the largest batch) also peak memory and memory traffic."""
    q = _data(n, dtype)
    clamp = jax.jit(_clamp_of)
    ct = jnp.asarray(np.random.default_rng(1).normal(size=q.shape), dtype)

    def vjp(lim_, x, t):
        out, pull = jax.vjp(lim_.clamp, x)
        return out, pull(t)[0]

    vjp = jax.jit(vjp)
    floor = jax.jit(floor_fn)
    jax.block_until_ready((clamp(lim, q), vjp(lim, q, ct), floor(q)))
    r = _reps(n)
    t_f, t_c, t_v = best_times([(floor, (q,)), (clamp, (lim, q)), (vjp, (lim, q, ct))], reps=r)
    g = np.asarray(vjp(lim, q, ct)[1])
    row = {"limit": name, "dtype": np.dtype(dtype).name, "n": n, "floor_ns": t_f / n * 1e9,
           "clamp_ns": t_c / n * 1e9, "vjp_ns": t_v / n * 1e9, "clamp_over_floor": t_c / t_f,
           "vjp_over_clamp": t_v / t_c, "vjp_nan": int((~np.isfinite(g)).sum())}
    if n == 1:  # XLA's flop estimates of the timed calls: PJRT runs those under 1000 inline
        row["clamp_flops"], row["vjp_flops"] = _flops(clamp, lim, q), _flops(vjp, lim, q, ct)
    if detail:
        compiled = clamp.lower(lim, q).compile()
        moved = _cost(compiled, "bytes accessed")
        row["xla_bytes_per_rotation"] = moved / n
        row["xla_bytes_over_floor"] = moved / _cost(floor.lower(q).compile(), "bytes accessed")
        mem = compiled.memory_analysis()
        if mem is not None:
            peak = _peak(mem)
            row["peak_bytes"] = int(peak)
            row["peak_over_input"] = peak / q.nbytes
            row["temp_over_input"] = mem.temp_size_in_bytes / q.nbytes
    return row


def _flops(f, *args) -> float:
    """XLA's flop estimate of the compiled ``f(*args)``."""
    return _cost(f.lower(*args).compile(), "flops")


def _call_times(f, *args, reps=200):
    jax.block_until_ready(f(*args))
    lat = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        lat.append(time.perf_counter() - t0)
    return lat


def _latency(lim, dtype, reps=200):
    """Single-rotation call, dispatch included: median / p90 seconds with the limit baked into
    the function (``jit(lim.clamp)``), median seconds with the limit as a jit argument
    (``jit(lambda lim, q: lim.clamp(q))``, how a learned limit is called), and XLA's flop
    estimate of the compiled call (PJRT's CPU client runs a call inline below 1000 flops, else
    hands it to a worker thread)."""
    q1 = _data(1, dtype)[0]
    f = jax.jit(lim.clamp)
    lat = _call_times(f, q1, reps=reps)
    lat_arg = _call_times(jax.jit(lambda li, x: li.clamp(x)), lim, q1, reps=reps)
    return float(np.median(lat)), float(np.percentile(lat, 90)), float(np.median(lat_arg)), _flops(f, q1)


_DISPATCH_M = np.linspace(0.1, 1.0, 4 * 300).reshape(4, 300).astype(np.float32)


def dispatch_reference(reps=300) -> dict:
    """The dispatch cost alone: median µs of three jitted calls on a (4,) float32 array,
    ``x * 2`` (a few flops: PJRT runs it inline) and ``sin(x @ M).sum() * x`` with a constant
    (4, 300) M (about 2700 flops: over PJRT's 1000-flop limit, so handed to a worker thread
    under default dispatch), and the latter followed by a 4-iteration while loop on a (4,)
    array, with their flop estimates."""
    x = jnp.ones(4, jnp.float32)
    m = jnp.asarray(_DISPATCH_M)

    def with_loop(x):  # the same, then 4 iterations of a tiny while loop, as GJK's
        def body(c):
            return c[0] + 1, jnp.sin(c[1]) * 1.0001
        return jax.lax.while_loop(lambda c: c[0] < 4, body, (0, jnp.sin(x @ m).sum() * x))[1]

    out = {}
    for name, fn in (("x*2", lambda x: x * 2), ("sin(x@M)", lambda x: jnp.sin(x @ m).sum() * x),
                     ("sin(x@M)+while(4)", with_loop)):
        f = jax.jit(fn)
        out[name] = {"latency_us": float(np.median(_call_times(f, x, reps=reps))) * 1e6, "flops": _flops(f, x)}
    return out


def _compile_time(lim, dtype, reps=1):
    """Seconds to trace, lower and compile ``jit(vmap(lim.clamp))`` for 1000 rotations: the
    median of ``reps`` compiles (each a new jit object: nothing is reused); and the last compiled
    call."""
    qb = _data(1000, dtype)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        compiled = jax.jit(jax.vmap(lim.clamp)).lower(qb).compile()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), compiled


def _peak(mem) -> float:
    """Arguments + outputs + temporaries of a compiled call, bytes, from its
    ``memory_analysis()`` (NaN where the backend gives none)."""
    if mem is None:
        return float("nan")
    return float(mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes)


def vmap_row(name, lim, n, dtype, reps):
    """``jit(vmap(clamp))`` (one rotation per example) against ``jit(clamp)`` on the (n, 4) batch,
    and clamp+VJP both ways: ns per rotation (best of ``reps`` rounds, the four calls in turn),
    the ratios, the vmapped clamp's peak memory over the input's size, and that vmap and batch
    agree."""
    q = _data(n, dtype)
    ct = jnp.asarray(np.random.default_rng(1).normal(size=q.shape), dtype)

    def vjp(f):
        return lambda lim_, x, t: jax.vjp(lambda a: f(lim_, a), x)[1](t)[0]

    batch = lambda lim_, x: lim_.clamp(x)  # noqa: E731
    vmapped = lambda lim_, x: jax.vmap(lim_.clamp)(x)  # noqa: E731
    calls = [(jax.jit(batch), (lim, q)), (jax.jit(vmapped), (lim, q)),
             (jax.jit(vjp(batch)), (lim, q, ct)), (jax.jit(vjp(vmapped)), (lim, q, ct))]
    outs = [np.asarray(f(*a)) for f, a in calls]
    t_b, t_v, t_bg, t_vg = best_times(calls, reps=reps)
    tol = 1e-4 if dtype == np.float32 else 1e-10
    return {"limit": name, "dtype": np.dtype(dtype).name, "n": n,
            "batch_ns": t_b / n * 1e9, "vmap_ns": t_v / n * 1e9, "vmap_over_batch": t_v / t_b,
            "batch_vjp_ns": t_bg / n * 1e9, "vmap_vjp_ns": t_vg / n * 1e9, "vmap_vjp_over_batch": t_vg / t_bg,
            "vmap_peak_over_input": _peak(calls[1][0].lower(lim, q).compile().memory_analysis()) / q.nbytes,
            "vmap_matches_batch": bool(np.abs(outs[0] - outs[1]).max() <= tol
                                       and np.abs(outs[2] - outs[3]).max() <= tol * (1 + np.abs(outs[2]).max()))}


def _hlo_computations(text: str) -> dict[str, list[str]]:
    """The computations of an HLO module's text: ``{name: [header line, instruction lines...]}``,
    the entry computation's name prefixed with ``ENTRY`` (a closing brace is a block of its own)."""
    comps = {}
    for block in re.split(r"\n(?=\S)", text):
        head = re.match(r"(ENTRY )?%?([\w.\-]+) ", block)
        if head:
            comps[("ENTRY" if head.group(1) else "") + head.group(2)] = block.split("\n")
    return comps


def _distinct_kernels(compiled) -> dict:
    """What an XLA CPU compile's time follows: the fusions of the optimized HLO, the distinct
    kernels among them (fusions with the same computation, names aside, share one compiled
    kernel; each distinct one is its own MLIR and LLVM module) and the instructions in those
    distinct kernels (experiments/PERFORMANCE.md, "What a compile's time follows")."""
    text = re.sub(r", metadata=\{[^}]*\}", "", compiled.as_text())
    comps = _hlo_computations(text)
    called = re.findall(r"= \S+ fusion\(.*?calls=%?([\w.\-]+)", text)

    def normalized(lines):  # the computation with its own and its values' names replaced by numbers
        names = {}
        body = re.sub(r"%[\w.\-]+", lambda m: names.setdefault(m.group(0), f"%{len(names)}"), "\n".join(lines[1:]))
        return re.sub(r"[\w.\-]+: ", ": ", re.sub(r"^%?[\w.\-]+", "", lines[0])) + body

    kernels = {normalized(comps[c]) for c in called if c in comps}
    return {"fusions": len(called), "distinct_kernels": len(kernels),
            "kernel_instructions": sum(k.count("\n") for k in kernels)}


def compile_and_latency(name, lim, dtype, reps=3):
    t_compile, compiled = _compile_time(lim, dtype, reps=reps)
    kernels = _distinct_kernels(compiled)
    med, p90, med_arg, flops = _latency(lim, dtype)
    return {"limit": name, "dtype": np.dtype(dtype).name, "compile_s": t_compile, **kernels,
            "latency_us_median": med * 1e6, "latency_us_p90": p90 * 1e6,
            "latency_us_limit_as_argument": med_arg * 1e6, "flops_n1": flops}


def sync_latencies(quick: bool) -> dict:
    """Single-rotation latency with ``jax_cpu_enable_async_dispatch=False`` (every call inline
    in the caller's thread). The flag is read when the CPU client is created, so this runs in a
    fresh interpreter: ``python -m experiments.bench --sync-latency-only``. The compile time is
    measured there too, first for each limit: a process that has compiled only the limits
    before it (in the main run each compile follows that limit's 10^6 timings)."""
    return _fresh_process("--sync-latency-only", quick)


# XLA's CPU compiler runs a while loop whose estimated bytes accessed (body and condition, once)
# are under this threshold as one compiled function (a "small call") instead of kernel by kernel
# through its runtime; the default is about 1 KB (a loop on 96 float32 values is hoisted, one on
# 128 is not), under which a 32-point hull's GJK loop for one rotation does not fall (float32:
# SwingHull about 4.8 KB, ConvexHull about 10.7 KB). 64 KB takes in the one-rotation loops and
# leaves batches of hulls' queries (10^2 and more) to the runtime's threads. XLA reads the
# option from XLA_FLAGS once per process, and it cannot be passed per jit (a map-valued field).
SMALL_LOOP_BYTES = 65536
SMALL_LOOP_OPTION = f"xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}"
_NO_HOISTING = {"xla_disable_hlo_passes": "small-while-loop-hoisting"}  # the pass that uses it


def _small_loops_env() -> dict:
    return {"XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_extra_options={SMALL_LOOP_OPTION}".strip()}


def small_loop_latencies(quick: bool) -> dict:
    """:func:`sync_latencies` again in a process whose XLA_FLAGS raise the small-loop threshold
    to ``SMALL_LOOP_BYTES``; there each baked-in call is also timed against the same call
    compiled without the hoisting pass, in alternating rounds (see :func:`_hoisting_ab`)."""
    return _fresh_process("--sync-latency-only", quick, _small_loops_env())


def _small_calls(compiled) -> int:
    """How many while loops XLA hoisted into one compiled function each."""
    return compiled.as_text().count('xla_cpu_small_call="true"')


def _probe_loop_hoisted() -> bool:
    """Whether this process hoists a 4-trip while loop on 1024 float32 values (about 16 KB): not
    under XLA's default threshold, yes under ``SMALL_LOOP_BYTES``."""
    def f(x):
        return jax.lax.while_loop(lambda c: c[0] < 4, lambda c: (c[0] + 1, jnp.sin(c[1]) * 1.0001), (0, x))[1]
    return _small_calls(jax.jit(f).lower(jnp.ones(1024, jnp.float32)).compile()) > 0


def _hoisting_ab(lim, dtype, on, rounds=5, reps=200, checks=100) -> dict:
    """The baked-in single-rotation call ``on`` (``jit(lim.clamp)`` compiled as this process
    does) against the same call compiled without the small-loop hoisting pass, timed in
    alternating rounds: the best of the rounds' median µs each, the hoisted loops in the latter,
    and the largest difference of their outputs over ``checks`` rotations (the two code
    generators may round differently: EllipticCylinder 3.6e-16 in float64; the others were
    bit-identical when this was written)."""
    q1 = _data(1, dtype)[0]
    off = jax.jit(lim.clamp).lower(q1).compile(compiler_options=_NO_HOISTING)
    diff = max(float(np.max(np.abs(np.asarray(on(x)) - np.asarray(off(x))))) for x in _data(checks, dtype))
    t_on, t_off = [], []
    for _ in range(rounds):
        t_on.append(np.median(_call_times(on, q1, reps=reps)))
        t_off.append(np.median(_call_times(off, q1, reps=reps)))
    return {"latency_us_hoisted": min(t_on) * 1e6, "latency_us_not_hoisted": min(t_off) * 1e6,
            "small_calls_not_hoisted": _small_calls(off), "max_abs_diff": diff}


def _fresh_process(flag: str, quick: bool, env: dict | None = None):
    """``python -m experiments.bench FLAG [--quick]`` in a fresh interpreter (``env`` added to
    the environment); the JSON it prints last."""
    cmd = [sys.executable, "-m", "experiments.bench", flag] + (["--quick"] if quick else [])
    res = subprocess.run(cmd, capture_output=True, text=True, check=True, env=dict(os.environ, **(env or {})))
    return json.loads(res.stdout.strip().splitlines()[-1])


def _sync_latency_main(quick: bool) -> None:
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    lims = limits()
    if quick:
        lims = {k: lims[k] for k in _QUICK}
    small = SMALL_LOOP_OPTION in os.environ.get("XLA_FLAGS", "")
    out = {"dispatch_reference": dispatch_reference(), "probe_loop_hoisted": _probe_loop_hoisted()}
    for name, lim in lims.items():
        for dt in (np.float32, np.float64):
            t_compile, _ = _compile_time(lim, dt)
            med, _, med_arg, _ = _latency(lim, dt)
            baked = jax.jit(lim.clamp).lower(_data(1, dt)[0]).compile()  # its loops, and the A/B's hoisted side
            row = {"latency_us": med * 1e6, "latency_us_limit_as_argument": med_arg * 1e6, "compile_s": t_compile,
                   "small_calls": _small_calls(baked)}
            if small:
                row.update(_hoisting_ab(lim, dt, baked))
            out[f"{name}|{np.dtype(dt).name}"] = row
    print(json.dumps(out))


# glibc serves every allocation over 32 MB (its largest mmap threshold) by mmap and unmaps it
# on free, so a call whose XLA temporaries exceed that faults every page of them in afresh
# (the kernel zeroes each one). With mmap off and one arena they come from the main heap and are
# reused: a worker thread's own arena grows only in 64 MB heaps, so larger temporaries (10^6
# rotations) were still mapped afresh with mmap off alone.
_NO_MMAP_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(2**40), "MALLOC_ARENA_MAX": "1"}
# The other way out: mappings still fresh per call, but glibc (>= 2.35) asks for transparent
# huge pages on them (madvise), so a call faults once per 2 MB instead of once per 4 KB page
# (needs /sys/kernel/mm/transparent_hugepage/enabled = madvise or always).
_HUGETLB_ENV = {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}


def allocator_rows(quick: bool) -> dict:
    """The float32 rows at the largest size again (``"rows"``), and :func:`profile_rows`
    (``"profile"``), each in a fresh process with glibc tuned: ``no_mmap`` (mmap off, one arena:
    ``_NO_MMAP_ENV``) and ``hugetlb`` (huge pages on its mappings: ``_HUGETLB_ENV``). What the
    page faults on fresh temporaries cost. Not the hulls."""
    return {"no_mmap": _fresh_process("--f32-big-only", quick, _NO_MMAP_ENV),
            "hugetlb": _fresh_process("--f32-big-only", quick, _HUGETLB_ENV)}


def _f32_big_main(quick: bool) -> None:
    lims = limits()
    lims = {k: lims[k] for k in _QUICK} if quick else {k: v for k, v in lims.items() if "Hull" not in k}
    n = 1000 if quick else 1_000_000
    print(json.dumps({"rows": [measure(name, lim, n, np.float32) for name, lim in lims.items()],
                      "profile": profile_rows(quick)}))


# ----------------------------------------------------------------------------- kernel profile

_NOT_KERNELS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while", "conditional"}
_ITEMSIZE = {"f32": 4, "f64": 8, "s32": 4, "u32": 4, "s64": 8, "u64": 8, "pred": 1, "s8": 1, "u8": 1}


# Elementwise work per output element of a kernel, by class (see _element_ops): what XLA's CPU
# emitter evaluates for each element it writes. Not counted: data movement and no-ops
# (reduce-precision at the type's own precision is the library's _shared, an identity).
_OP_CLASS = {"divide": "divide", "sqrt": "sqrt", "rsqrt": "sqrt", "cbrt": "sqrt",
             **{op: "transcendental" for op in ("exponential", "exponential-minus-one", "log", "log-plus-one",
                                                "sine", "cosine", "tan", "atan2", "tanh", "power", "logistic",
                                                "erf")}}
_NOT_OPS = {"parameter", "constant", "bitcast", "broadcast", "reshape", "slice", "dynamic-slice",
            "get-tuple-element", "tuple", "iota", "reduce-precision", "copy", "transpose", "concatenate", "pad"}
_OP_KINDS = ("divide", "sqrt", "transcendental", "other")
# one HLO instruction: ROOT, name, shape, opcode, operands, the rest (attributes)
_INSTR = re.compile(r"\s*(ROOT )?%([\w.\-]+) = (\(.*?\)|\S+) ([\w\-]+)\(([^)]*)\)(.*)$")


def _size(dims: str) -> int:
    """Element count of an HLO array's dimensions ``"d0,d1,..."`` (1 for a scalar)."""
    return int(np.prod([int(d) for d in dims.split(",") if d] or [1]))


def _elements(shape: str) -> int:
    """The largest element count among the arrays of an HLO shape (a tuple's components)."""
    return max([_size(dims) for dims in re.findall(r"\[([\d,]*)\]", shape)] or [1])


def _element_ops(comps: dict, fused: str) -> dict[str, float]:
    """Operations one run of the fusion computing ``fused`` evaluates per element of its output,
    by class (``divide``, ``sqrt``, ``transcendental``, ``other``), counted on its optimized
    HLO: each instruction in the cone of the root once. A root that concatenates (the stacked
    output of several components) evaluates for each element only its own operand's cone, so
    there the cones are counted per operand, weighted by the operand's share of the elements:
    what they share is evaluated once per operand."""
    ins, root = {}, None
    for ln in comps[fused]:
        m = _INSTR.match(ln)
        if m:
            ins[m.group(2)] = (m.group(4), re.findall(r"%([\w.\-]+)", m.group(5)), _elements(m.group(3)))
            root = m.group(2) if m.group(1) else root
    while ins[root][0] in ("bitcast", "reshape", "copy", "transpose") and ins[root][1]:
        root = ins[root][1][0]

    def cone(name, seen):
        stack = [name]
        while stack:
            x = stack.pop()
            if x in ins and x not in seen:
                seen.add(x)
                stack.extend(ins[x][1])
        return seen

    op, args, elems = ins[root]
    parts = [(cone(a, set()), ins[a][2] / elems) for a in args] if op == "concatenate" else [(cone(root, set()), 1.0)]
    out = dict.fromkeys(_OP_KINDS, 0.0)
    for names, share in parts:
        for x in names:
            if ins[x][0] not in _NOT_OPS:
                out[_OP_CLASS.get(ins[x][0], "other")] += share
    return out


def _hlo_kernels(compiled) -> dict[str, dict]:
    """The kernels of a compiled CPU call, from its optimized HLO: every instruction of the entry
    computation and of while-loop bodies and conditions that is not bookkeeping (parameters,
    tuples, bitcasts, the loops themselves), as ``{name: {"op", "bytes", "in_loop"}}``, where
    ``bytes`` is the sizes of its operands and result (each read or written once: the memory
    traffic of one pass; a kernel in a loop runs once per trip), and ``ops`` (fusions) the
    operations it evaluates per output element (:func:`_element_ops`) times its element count."""
    text = re.sub(r"/\*.*?\*/", "", compiled.as_text())
    comps = {k: v[1:] for k, v in _hlo_computations(text).items()}
    loops = set()
    for lines in comps.values():
        for ln in lines:
            loops.update(re.findall(r"(?:body|condition)=%([\w.\-]+)", ln))
    shapes, out = {}, {}
    for cname, lines in comps.items():
        if not (cname.startswith("ENTRY") or cname in loops):
            continue
        for ln in lines:
            m = _INSTR.match(ln)
            if not m:
                continue
            _, name, shape, op, args, attrs = m.groups()
            shapes[name] = sum(_ITEMSIZE.get(t, 4) * _size(dims)
                               for t, dims in re.findall(r"\b([a-z]+\d*)\[([\d,]*)\]", shape))
            if op not in _NOT_KERNELS:
                operands = re.findall(r"%([\w.\-]+)", args)
                out[name] = {"op": op, "bytes": shapes[name] + sum(shapes.get(a, 0) for a in operands),
                             "in_loop": cname in loops}
                called = re.search(r"calls=%([\w.\-]+)", attrs)
                if op == "fusion" and called and called.group(1) in comps:
                    per = _element_ops(comps, called.group(1))
                    out[name]["ops"] = {k: v * _elements(shape) for k, v in per.items()}
    return out


def kernel_profile(fn, args, n: int, reps: int = 5) -> dict:
    """XLA's kernels of the jitted ``fn(*args)`` for ``n`` rotations and their time, from a
    ``jax.profiler`` trace of ``reps`` calls (XLA's CPU runtime records one event per kernel run,
    named after its HLO instruction, spanning its partitions on the worker threads): per kernel
    ns per rotation per call, runs per call (a loop's trips), the bytes one run moves and the
    operations it evaluates, per rotation (``ops_per_rotation``: divides, square roots,
    transcendentals, other elementwise ops; :func:`_element_ops`); ``kernel_ns`` their sum (the
    loops' own bookkeeping left out), ``wall_ns`` the calls' time, ``ops_per_rotation`` the
    call's operations per rotation, loops' trips counted."""
    f = jax.jit(fn).lower(*args).compile()  # the executable whose HLO is read is the one traced
    kernels = _hlo_kernels(f)
    jax.block_until_ready(f(*args))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            t0 = time.perf_counter()
            for _ in range(reps):
                jax.block_until_ready(f(*args))
            wall = time.perf_counter() - t0
        (path,) = glob.glob(os.path.join(d, "**", "*.trace.json.gz"), recursive=True)
        with gzip.open(path) as fh:
            events = [e for e in json.load(fh)["traceEvents"] if e.get("ph") == "X" and e.get("name") in kernels]
    rows = {}
    for e in events:
        r = rows.setdefault(e["name"], {"kernel": e["name"], "ns": 0.0, "runs": 0})
        r["ns"] += e["dur"] * 1e3 / reps / n
        r["runs"] += 1
    for name, r in rows.items():
        ops = kernels[name].get("ops", {})
        r["ops_per_rotation"] = {k: v / n for k, v in ops.items()}
        r.update(runs=r["runs"] / reps, op=kernels[name]["op"], bytes_per_rotation=kernels[name]["bytes"] / n,
                 in_loop=kernels[name]["in_loop"])
    rows = sorted(rows.values(), key=lambda r: -r["ns"])
    return {"n": n, "kernels": len(kernels), "kernels_in_loops": sum(k["in_loop"] for k in kernels.values()),
            "kernel_ns": sum(r["ns"] for r in rows), "wall_ns": wall / reps / n * 1e9,
            "bytes_per_rotation": sum(r["bytes_per_rotation"] * r["runs"] for r in rows),
            "ops_per_rotation": {k: sum(r["ops_per_rotation"].get(k, 0) * r["runs"] for r in rows)
                                 for k in _OP_KINDS},
            "rows": rows}


def profile_rows(quick: bool) -> dict:
    """:func:`kernel_profile` of the floor, the clamp and clamp+VJP of the issue's target row
    (SwingTwist qvec swing_twist, float32) at the largest batch."""
    name = _QUICK[0]
    lim = limits()[name]
    n = 1000 if quick else 1_000_000
    q = jnp.asarray(_data(n, np.float32))
    ct = jnp.cos(3 * q)
    calls = {"floor": (floor_fn, (q,)), "clamp": (lim.clamp, (q,)),
             "clamp+VJP": (lambda x, t: jax.vjp(lim.clamp, x)[1](t)[0], (q, ct))}
    return {"limit": name, "dtype": "float32",
            **{k: kernel_profile(f, args, n, reps=2 if quick else 5) for k, (f, args) in calls.items()}}

# ----------------------------------------------------------------------------- NumPy baseline


def numpy_swing_twist_clamp(q, twist_lo, twist_hi, a1, a2, newton_steps=20):
    """Vectorized float64 NumPy SwingTwist.clamp, qvec space, swing_twist order, twist axis x.

    q = s ⊗ t: t = (w, x, 0, 0)/norm, s = q ⊗ t*; twist angle clamped to the nearest limit; the
    swing's (y, z) clamped to the ellipse (sin(a1/2), sin(a2/2)) by Newton on the secular equation
    from the lower bound (the textbook route); w rebuilt; q' = s' ⊗ t'.
    """
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = q * np.where(q[:, :1] < 0, -1, 1)
    w, x, y, z = q.T
    n = np.hypot(w, x)
    tw = np.where(n > 0, w / np.where(n > 0, n, 1), 1.0)
    tx = np.where(n > 0, x / np.where(n > 0, n, 1), 0.0)
    # s = q ⊗ conj(t), t = (tw, tx, 0, 0)
    sy = y * tw - z * tx
    sz = z * tw + y * tx
    theta = 2 * np.arctan2(tx, tw)
    inside = (theta >= twist_lo) & (theta <= twist_hi)
    d_lo = np.abs(np.angle(np.exp(1j * (theta - twist_lo))))
    d_hi = np.abs(np.angle(np.exp(1j * (theta - twist_hi))))
    theta = np.where(inside, theta, np.where(d_lo <= d_hi, twist_lo, twist_hi))
    ctw, ctx = np.cos(theta / 2), np.sin(theta / 2)
    ra, rb = np.sin(a1 / 2), np.sin(a2 / 2)
    py, pz = np.abs(sy), np.abs(sz)
    out = (py / ra) ** 2 + (pz / rb) ** 2 > 1
    t = np.maximum(0, np.maximum(ra * py - ra * ra, rb * pz - rb * rb))
    for _ in range(newton_steps):
        ey, ez = ra * py / (ra * ra + t), rb * pz / (rb * rb + t)
        f = ey * ey + ez * ez - 1
        df = -2 * (ey * ey / (ra * ra + t) + ez * ez / (rb * rb + t))
        t = np.where(out, t - f / np.where(df != 0, df, -1), t)
    cy = np.where(out, ra * ra * py / (ra * ra + t), py) * np.sign(sy)
    cz = np.where(out, rb * rb * pz / (rb * rb + t), pz) * np.sign(sz)
    cw = np.sqrt(np.maximum(0, 1 - cy * cy - cz * cz))
    # q' = s' ⊗ t', s' = (cw, 0, cy, cz), t' = (ctw, ctx, 0, 0)
    res = np.stack([cw * ctw, cw * ctx, cy * ctw + cz * ctx, cz * ctw - cy * ctx], -1)
    return res * np.where(res[:, :1] < 0, -1, 1)


def numpy_baseline(n):
    q64 = random_quats(n, seed=0)
    lo, hi, a1, a2 = D(-60), D(90), D(100), D(70)
    numpy_swing_twist_clamp(q64[:1000], lo, hi, a1, a2)
    t = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        ref = numpy_swing_twist_clamp(q64, lo, hi, a1, a2)
        t = min(t, time.perf_counter() - t0)
    lim = jl.SwingTwist((lo, hi), (a1, a2))
    rows = []
    for dtype in (np.float64, np.float32):
        c = np.asarray(jax.jit(_clamp_of)(lim, jnp.asarray(q64, dtype)), np.float64)
        err = np.minimum(np.abs(c - ref).max(-1), np.abs(c + ref).max(-1))
        rows.append({"dtype": np.dtype(dtype).name, "max_abs_diff_vs_numpy": float(err.max())})
    return {"n": n, "numpy_ns": t / n * 1e9, "agreement": rows}


def straightforward_clamp(q, twist_lo, twist_hi, a1, a2, newton_steps=8):
    """What a user would write in JAX without this library, for the issue's target row:
    ``SwingTwist.clamp`` in qvec space, swing_twist order, twist axis x, on a ``(n, 4)`` batch.

    The steps of :func:`numpy_swing_twist_clamp`, with the twist clamped through its half-angle
    unit vector (no atan2 / sin / cos per rotation, as the library does), the ellipse by plain
    Newton on F from the lower bound in a ``fori_loop`` (``newton_steps``; 0: the lower bound
    alone, the pipeline without the iteration), the output stacked along a leading axis and
    moved last (XLA's CPU backend emits a minor-axis stack element by element). One guard (the
    twist's normalization at w = x = 0); no implicit gradient, no fusion-consistency or
    overflow care, no asymmetric limits. A bound on what the library's forward clamp can cost
    on XLA's CPU backend, not a replacement for it.
    """
    f = q.dtype.type  # a where of two Python floats alone would be float64
    k = jnp.where(q[:, 0] < 0, f(-1), f(1)) / jnp.sqrt(jnp.sum(q * q, -1))
    w, x, y, z = (q[:, i] * k for i in range(4))
    n2 = w * w + x * x
    ok = n2 > float(np.finfo(q.dtype).eps) ** 2
    inv = jnp.sqrt(jnp.where(ok, n2, 1)) / jnp.where(ok, n2, 1)
    tw, tx = jnp.where(ok, w * inv, 1), jnp.where(ok, x * inv, 0)
    sy, sz = y * tw - z * tx, z * tw + y * tx
    # twist: the nearer end by angle (half angles: φ vs β by the sign of sin(φ − β)); the limit's
    # numbers as Python floats, which keep q's dtype (NumPy float64 scalars would promote it)
    lo, hi, mid = float(twist_lo) / 2, float(twist_hi) / 2, (float(twist_lo) + float(twist_hi)) / 4
    c_lo, s_lo, c_hi, s_hi, c_m, s_m = (math.cos(lo), math.sin(lo), math.cos(hi), math.sin(hi), math.cos(mid),
                                        math.sin(mid))
    above = tx * c_hi - tw * s_hi > 0
    below = tx * c_lo - tw * s_lo < 0
    to_hi = jnp.where(above, (mid > 0) | (-tx * s_m - tw * c_m < 0), (mid > 0) & (tx * s_m + tw * c_m < 0))
    ctw = jnp.where(above | below, jnp.where(to_hi, f(c_hi), f(c_lo)), tw)
    ctx = jnp.where(above | below, jnp.where(to_hi, f(s_hi), f(s_lo)), tx)
    ra, rb = math.sin(float(a1) / 2), math.sin(float(a2) / 2)
    py, pz = jnp.abs(sy), jnp.abs(sz)
    out = (py / ra) ** 2 + (pz / rb) ** 2 > 1
    t = jnp.maximum(0, jnp.maximum(ra * py - ra * ra, rb * pz - rb * rb))

    def step(_, t):
        iy, iz = 1 / (ra * ra + t), 1 / (rb * rb + t)
        ey, ez = ra * py * iy, rb * pz * iz
        df = -2 * (ey * ey * iy + ez * ez * iz)
        return t - (ey * ey + ez * ez - 1) / jnp.where(df < 0, df, -1)

    t = jax.lax.fori_loop(0, newton_steps, step, t)
    cy = jnp.where(out, ra * ra * py / (ra * ra + t), py) * jnp.sign(sy)
    cz = jnp.where(out, rb * rb * pz / (rb * rb + t), pz) * jnp.sign(sz)
    cw = jnp.sqrt(jnp.maximum(0, 1 - cy * cy - cz * cz))
    cols = [cw * ctw, cw * ctx, cy * ctw + cz * ctx, cz * ctw - cy * ctx]
    return jnp.moveaxis(jnp.stack(cols, 0), 0, -1)


def straightforward_baseline(n: int, reps: int) -> dict:
    """:func:`straightforward_clamp` (8 Newton steps, and none) against the library's clamp and
    the floor, float32, in interleaved rounds on the same data; and its agreement (up to sign)."""
    lo, hi, a1, a2 = D(-60), D(90), D(100), D(70)
    q = _data(n, np.float32)
    lim = jl.SwingTwist((lo, hi), (a1, a2))
    plain = jax.jit(lambda x: straightforward_clamp(x, lo, hi, a1, a2))
    bare = jax.jit(lambda x: straightforward_clamp(x, lo, hi, a1, a2, newton_steps=0))
    clamp, floor = jax.jit(_clamp_of), jax.jit(floor_fn)
    calls = [(floor, (q,)), (clamp, (lim, q)), (plain, (q,)), (bare, (q,))]
    jax.block_until_ready([f(*a) for f, a in calls])
    t_f, t_c, t_p, t_b = best_times(calls, reps=reps)
    def diff(x):  # per rotation, up to sign
        a, b = np.asarray(plain(x), np.float64), np.asarray(clamp(lim, x), np.float64)
        return np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))

    sing = diff(jnp.asarray(singular_quats(), np.float32))
    return {"n": n, "dtype": "float32", "floor_ns": t_f / n * 1e9, "library_ns": t_c / n * 1e9,
            "straightforward_ns": t_p / n * 1e9, "straightforward_no_newton_ns": t_b / n * 1e9,
            "max_abs_diff_vs_library": float(diff(q).max()), "singular_set": int(sing.size),
            "singular_set_differing": int((sing > 1e-4).sum())}


# ----------------------------------------------------------------------------- scaling


def _random_swing_twists(m: int, rng) -> jl.SwingTwist:
    """m SwingTwist limits (batch (m,)): twist in [-1.5, -0.1] x [0.1, 1.5], swing in [0.2, 2]."""
    # swing as a pair of (m,) arrays: a (2, 2) array would be one asymmetric limit
    return jl.SwingTwist(np.stack([rng.uniform(-1.5, -0.1, m), rng.uniform(0.1, 1.5, m)], -1),
                         tuple(rng.uniform(0.2, 2.0, (2, m))))


def scaling(sizes, joints, dtype=np.float32):
    lim = jl.SwingTwist(D((-60, 90)), D((100, 70)))
    clamp = jax.jit(_clamp_of)
    floor = jax.jit(floor_fn)
    by_n = []
    for n in sizes:
        q = _data(n, dtype)
        jax.block_until_ready((clamp(lim, q), floor(q)))
        r = _reps(n)
        t_c = best_time(clamp, lim, q, reps=r, warm=False)
        by_n.append({"n": n, "clamp_s": t_c, "floor_s": best_time(floor, q, reps=r, warm=False)})
        progress(f"scaling n={n}")
    by_j = []
    n_rot = sizes[-2] if len(sizes) > 1 else sizes[0]
    for j in joints:
        lim_j = _random_swing_twists(j, np.random.default_rng(j))
        q = _data(max(1, n_rot // j) * j, dtype).reshape(-1, j, 4)
        jax.block_until_ready((clamp(lim_j, q), clamp(lim, q)))
        m = q.shape[0] * j
        t = best_time(clamp, lim_j, q, reps=_reps(m), warm=False)
        t1 = best_time(clamp, lim, q, reps=_reps(m), warm=False)
        by_j.append({"joints": j, "rotations": m, "clamp_s": t, "ns_per_rotation": t / m * 1e9,
                     "one_limit_ns_per_rotation": t1 / m * 1e9})
    # a limit per rotation (as under vmap over limits and rotations): (m, 2) twist, (m, 2) swing
    lim_m = _random_swing_twists(n_rot, np.random.default_rng(7))
    q = _data(n_rot, dtype)
    jax.block_until_ready(clamp(lim_m, q))
    t = best_time(clamp, lim_m, q, reps=_reps(n_rot), warm=False)
    one = next(r for r in by_n if r["n"] == n_rot)  # the same batch, one limit
    by_j.append({"joints": "per rotation", "rotations": n_rot, "clamp_s": t, "ns_per_rotation": t / n_rot * 1e9,
                 "one_limit_ns_per_rotation": one["clamp_s"] / n_rot * 1e9})
    return by_n, by_j


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sync-latency-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--f32-big-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    quick = args.quick
    if args.sync_latency_only:
        return _sync_latency_main(quick)
    if args.f32_big_only:
        return _f32_big_main(quick)
    sizes = [1, 1000] if quick else [1, 100, 10_000, 1_000_000]
    lims = limits()
    if quick:
        lims = {k: lims[k] for k in _QUICK}
    rows, lat = [], []
    for name, lim in lims.items():
        for dtype in (np.float32, np.float64):
            for n in sizes:
                rows.append(measure(name, lim, n, dtype, detail=n == max(sizes)))
            lat.append(compile_and_latency(name, lim, dtype, reps=1 if quick else 3))
            progress(f"{name} {np.dtype(dtype).name}")
    ref = dispatch_reference()
    sync = sync_latencies(quick)
    ref_sync = sync.pop("dispatch_reference")
    small = small_loop_latencies(quick)
    ref_small = small.pop("dispatch_reference")
    probe = {"default": sync.pop("probe_loop_hoisted"), "small_loops": small.pop("probe_loop_hoisted")}
    for lr in lat:
        key = f"{lr['limit']}|{lr['dtype']}"
        fresh, sm = sync[key], small[key]
        lr["latency_us_sync_dispatch"], lr["compile_s_fresh_process"] = fresh["latency_us"], fresh["compile_s"]
        lr["latency_us_sync_dispatch_limit_as_argument"] = fresh["latency_us_limit_as_argument"]
        lr["small_calls"] = fresh["small_calls"]
        lr["small_loops"] = sm
    dispatch = {k: {"flops": v["flops"], "latency_us": v["latency_us"],
                    "latency_us_sync_dispatch": ref_sync[k]["latency_us"],
                    "latency_us_sync_small_loops": ref_small[k]["latency_us"]} for k, v in ref.items()}
    progress("latency with synchronous dispatch, default and with XLA's small-loop threshold raised")
    alloc = allocator_rows(quick)
    progress("float32 rows with glibc's mmap off / with huge pages")
    prof = {"default": profile_rows(quick), **{k: v["profile"] for k, v in alloc.items()}}
    alloc = {k: v["rows"] for k, v in alloc.items()}
    progress("kernel profiles")
    n_vmap = 1000 if quick else 100_000
    vm = [vmap_row(name, lim, n_vmap, dt, 2 if quick else 5) for name, lim in lims.items()
          for dt in (np.float32, np.float64)]
    progress("vmap over rotations")
    base = numpy_baseline(1000 if quick else 1_000_000)
    plain = straightforward_baseline(1000 if quick else 1_000_000, 2 if quick else 9)
    progress("NumPy and straightforward JAX baselines")
    by_n, by_j = scaling([1, 1000] if quick else [10**k for k in range(8)],
                         [1, 4] if quick else [1, 2, 4, 8, 16, 32, 64])

    big = max(sizes)
    print(f"\nns per rotation at n = {big} (floor: elementwise pass over the same (n, 4) array), "
          f"{jax.devices()[0].device_kind}")
    print(f"{'limit':<30} {'dtype':>7} {'floor':>6} {'clamp':>8} {'c/floor':>7} {'+VJP':>8} {'vjp/c':>6} "
          f"{'NaN':>4} {'peak/in':>7} {'B/rot':>6} {'B/floor':>7} {'compile s':>9} {'fresh':>5}")
    for r in rows:
        if r["n"] != big:
            continue
        lr = next(x for x in lat if x["limit"] == r["limit"] and x["dtype"] == r["dtype"])
        print(f"{r['limit']:<30} {r['dtype']:>7} {r['floor_ns']:6.2f} {r['clamp_ns']:8.1f} "
              f"{r['clamp_over_floor']:7.1f} {r['vjp_ns']:8.1f} {r['vjp_over_clamp']:6.2f} {r['vjp_nan']:>4} "
              f"{r.get('peak_over_input', float('nan')):7.1f} {r['xla_bytes_per_rotation']:6.0f} "
              f"{r['xla_bytes_over_floor']:7.1f} {lr['compile_s']:9.2f} "
              f"{lr['compile_s_fresh_process']:5.2f}")
    print("B/rot: bytes read and written per rotation by XLA's cost analysis of the compiled clamp, a lower "
          "bound (it counts a while loop's body once); B/floor: the same over the floor's (32 float32, 64 "
          "float64).")
    print("compile s: trace + lower + compile of jit(vmap(clamp)), 1000 rotations, after the limit's timings "
          "(median of 3, one with --quick); fresh: the first compile of the limit in a fresh process (with the sync "
          "latencies).")
    print(f"\nwhat the compile follows (jit(vmap(clamp)), 1000 rotations, optimized HLO)\n{'limit':<30} {'dtype':>7} "
          f"{'fusions':>7} {'distinct kernels':>16} {'their instructions':>18}")
    for lr in lat:
        print(f"{lr['limit']:<30} {lr['dtype']:>7} {lr['fusions']:7d} {lr['distinct_kernels']:16d} "
              f"{lr['kernel_instructions']:18d}")
    print(f"\nfloat32, n = {big}, ns per rotation: default allocator | glibc's mmap off (MALLOC_MMAP_MAX_=0 "
          "MALLOC_ARENA_MAX=1) | huge pages (GLIBC_TUNABLES=glibc.malloc.hugetlb=1), each a fresh process; "
          "XLA's temporaries per call")
    print(f"{'limit':<30} {'floor':>6} {'clamp':>7} {'+VJP':>7} {'vjp/c':>6} | {'floor':>6} {'clamp':>7} "
          f"{'+VJP':>7} {'vjp/c':>6} {'c/floor':>7} | {'clamp':>7} {'+VJP':>7} {'vjp/c':>6} | {'temp MB':>7}")
    for m, h in zip(alloc["no_mmap"], alloc["hugetlb"]):
        r = next(x for x in rows if x["limit"] == m["limit"] and x["dtype"] == "float32" and x["n"] == big)
        print(f"{r['limit']:<30} {r['floor_ns']:6.2f} {r['clamp_ns']:7.1f} {r['vjp_ns']:7.1f} "
              f"{r['vjp_over_clamp']:6.2f} | {m['floor_ns']:6.2f} {m['clamp_ns']:7.1f} {m['vjp_ns']:7.1f} "
              f"{m['vjp_over_clamp']:6.2f} {m['clamp_over_floor']:7.1f} | {h['clamp_ns']:7.1f} {h['vjp_ns']:7.1f} "
              f"{h['vjp_over_clamp']:6.2f} | {r.get('temp_over_input', float('nan')) * 16 * big / 2**20:7.1f}")
    print("glibc maps allocations over 32 MB (its largest mmap threshold) fresh on every call and unmaps them "
          "on free: each call then faults in (and the kernel zeroes) every page of its temporaries, once per "
          "4 KB page, or once per 2 MB with huge pages. temp MB: the clamp's (XLA's memory analysis).")
    print(f"\nXLA's kernels of {prof['default']['limit']} float32, n = {big}, from jax.profiler traces: kernels "
          "(in loops), their time and the call's, ns per rotation, bytes one run of each moves per rotation "
          "(operands + result, loops' trips counted); then the slowest kernels, ns / bytes per rotation")
    print(f"{'allocator':<9} {'call':<9} {'kernels':>7} {'loops':>5} {'kern ns':>7} {'wall ns':>7} {'B/rot':>6} "
          f"{'ops/rot: div':>12} {'sqrt':>5} {'other':>6} | slowest")
    for alloc_name, pr in prof.items():
        for call in ("floor", "clamp", "clamp+VJP"):
            p = pr[call]
            top = ", ".join(f"{r['kernel']} {r['ns']:.1f}/{r['bytes_per_rotation']:.0f}" for r in p["rows"][:3])
            o = p["ops_per_rotation"]
            print(f"{alloc_name:<9} {call:<9} {p['kernels']:7d} {p['kernels_in_loops']:5d} {p['kernel_ns']:7.1f} "
                  f"{p['wall_ns']:7.1f} {p['bytes_per_rotation']:6.0f} {o['divide']:12.1f} {o['sqrt']:5.1f} "
                  f"{o['other']:6.0f} | {top}")
    print("\nsingle-rotation latency, µs (jitted, dispatch included): limit baked in (jit(lim.clamp)) / "
          "limit as a jit argument")
    print(f"{'limit':<30} {'dtype':>7} {'flops':>6} {'default':>8} {'def. arg':>8} {'sync':>8} {'sync arg':>8}")
    for lr in lat:
        print(f"{lr['limit']:<30} {lr['dtype']:>7} {lr['flops_n1']:6.0f} {lr['latency_us_median']:8.1f} "
              f"{lr['latency_us_limit_as_argument']:8.1f} {lr['latency_us_sync_dispatch']:8.1f} "
              f"{lr['latency_us_sync_dispatch_limit_as_argument']:8.1f}")
    for k, v in dispatch.items():
        print(f"{'reference: ' + k:<30} {'float32':>7} {v['flops']:6.0f} {v['latency_us']:8.1f} {'':>8} "
              f"{v['latency_us_sync_dispatch']:8.1f}")
    print("default: PJRT's default (async) dispatch; sync: with jax_cpu_enable_async_dispatch=False (a fresh "
          "process). flops: XLA's estimate for one rotation; PJRT's CPU client runs calls under 1000 inline, "
          "others on a worker thread. The references are not limits: the dispatch cost alone, without and "
          "with a while loop.")
    print(f"\nsingle-rotation latency, µs, synchronous dispatch, in a process with XLA_FLAGS="
          f"--xla_backend_extra_options={SMALL_LOOP_OPTION} (probe loop hoisted: default {probe['default']}, "
          f"here {probe['small_loops']}): baked in / as a jit argument / compile s; then the baked-in call "
          "hoisted vs compiled without the hoisting pass, alternating rounds; while loops run as one function "
          "(small calls) by default / here; diff: the largest output difference, hoisted vs not, 100 rotations")
    print(f"{'limit':<30} {'dtype':>7} {'sync':>8} {'sync arg':>8} {'compile':>7} | {'hoisted':>8} {'not':>8} "
          f"{'diff':>7} | {'calls':>5} {'here':>5}")
    for lr in lat:
        sm = lr["small_loops"]
        print(f"{lr['limit']:<30} {lr['dtype']:>7} {sm['latency_us']:8.1f} {sm['latency_us_limit_as_argument']:8.1f} "
              f"{sm['compile_s']:7.2f} | {sm['latency_us_hoisted']:8.1f} {sm['latency_us_not_hoisted']:8.1f} "
              f"{sm['max_abs_diff']:7.1e} | {lr['small_calls']:5d} {sm['small_calls']:5d}")
    for k, v in dispatch.items():
        print(f"{'reference: ' + k:<30} {'float32':>7} {v['latency_us_sync_small_loops']:8.1f}")
    print("\none rotation, limit as a jit argument: µs per call of clamp and of clamp+VJP, their ratio, and "
          "XLA's flop estimate of each (calls under 1000 run inline)")
    print(f"{'limit':<30} {'dtype':>7} {'clamp':>7} {'+VJP':>7} {'vjp/c':>6} {'flops':>6} {'VJP fl':>6}")
    for r in rows:
        if r["n"] == 1:
            print(f"{r['limit']:<30} {r['dtype']:>7} {r['clamp_ns'] / 1e3:7.1f} {r['vjp_ns'] / 1e3:7.1f} "
                  f"{r['vjp_over_clamp']:6.2f} {r['clamp_flops']:6.0f} {r['vjp_flops']:6.0f}")
    print(f"\njit(vmap(clamp)) (one rotation per example) against jit(clamp) on the (n, 4) batch, n = {n_vmap}: "
          "ns per rotation, ratio; the same for clamp+VJP; the vmapped clamp's peak memory over the input")
    print(f"{'limit':<30} {'dtype':>7} {'batch':>7} {'vmap':>7} {'v/b':>5} | {'+VJP b':>7} {'+VJP v':>7} "
          f"{'v/b':>5} | {'peak/in':>7} {'same':>5}")
    for r in vm:
        print(f"{r['limit']:<30} {r['dtype']:>7} {r['batch_ns']:7.1f} {r['vmap_ns']:7.1f} "
              f"{r['vmap_over_batch']:5.2f} | {r['batch_vjp_ns']:7.1f} {r['vmap_vjp_ns']:7.1f} "
              f"{r['vmap_vjp_over_batch']:5.2f} | "
              f"{r['vmap_peak_over_input']:7.1f} {str(r['vmap_matches_batch']):>5}")
    print(f"\nNumPy float64 SwingTwist.clamp (qvec, vectorized, 20 Newton steps), n = {base['n']}: "
          f"{base['numpy_ns']:.1f} ns/rotation; max |JAX − NumPy| "
          + ", ".join(f"{a['dtype']} {a['max_abs_diff_vs_numpy']:.1e}" for a in base["agreement"]))
    print(f"\nstraightforward JAX SwingTwist.clamp (qvec, float32, n = {plain['n']}, the issue's target row written "
          "without the library's guards and gradients; interleaved rounds), ns/rotation: floor "
          f"{plain['floor_ns']:.2f}, library {plain['library_ns']:.1f}, straightforward (8 plain Newton steps) "
          f"{plain['straightforward_ns']:.1f}, the same without the Newton iteration "
          f"{plain['straightforward_no_newton_ns']:.1f}; max |straightforward − library| "
          f"{plain['max_abs_diff_vs_library']:.1e} on uniform rotations; on the singular set (identity, "
          "angles at and near π, w = 0, w = x = 0, gimbal locks) it differs by more than 1e-4 on "
          f"{plain['singular_set_differing']} of {plain['singular_set']} rotations")
    print("\nscaling, SwingTwist qvec float32: n, clamp ns/rot, floor ns/rot")
    for r in by_n:
        print(f"  {r['n']:>9} {r['clamp_s'] / r['n'] * 1e9:10.1f} {r['floor_s'] / r['n'] * 1e9:8.2f}")
    print("joints per call, (n/J, J, 4) array: joints, rotations, ns/rot with one limit per joint "
          "(broadcast), with one limit for all; last row one limit per rotation")
    for r in by_j:
        print(f"  {str(r['joints']):>12} {r['rotations']:>9} {r['ns_per_rotation']:8.1f} "
              f"{r['one_limit_ns_per_rotation']:8.1f}")

    out = {"device": jax.devices()[0].device_kind, "rows": rows, "compile_latency": lat,
           "dispatch_reference": dispatch, "small_loop_option": SMALL_LOOP_OPTION,
           "small_loop_probe_hoisted": probe, "numpy": base, "straightforward_jax": plain,
           "float32_no_mmap": alloc["no_mmap"], "float32_hugetlb": alloc["hugetlb"], "kernel_profile": prof, "vmap": vm,
           "scaling_n": by_n, "scaling_joints": by_j, "quick": quick}
    def draw(plt):
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
        ns = [r["n"] for r in by_n]
        ax[0].loglog(ns, [r["clamp_s"] for r in by_n], "o-", label="SwingTwist.clamp f32")
        ax[0].loglog(ns, [r["floor_s"] for r in by_n], "s--", label="floor (elementwise pass)")
        ax[0].set_xlabel("rotations per call")
        ax[0].set_ylabel("seconds per call")
        ax[0].legend()
        rj = [r for r in by_j if isinstance(r["joints"], int)]
        js = [r["joints"] for r in rj]
        ax[1].semilogx(js, [r["ns_per_rotation"] for r in rj], "o-", label="a limit per joint")
        ax[1].semilogx(js, [r["one_limit_ns_per_rotation"] for r in rj], "s--", label="one limit")
        ax[1].legend()
        ax[1].set_xlabel("joints per call")
        ax[1].set_ylabel("ns per rotation")
        return fig

    write_results("bench_quick" if quick else "bench", out, draw)
    return out


if __name__ == "__main__":
    main()
