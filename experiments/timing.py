"""Timing and progress helpers shared by the benchmark scripts."""

from __future__ import annotations

import sys
import time

import jax
import numpy as np


def best_time(fn, *args, reps: int = 5, warm: bool = True) -> float:
    """Best wall time (seconds) of ``fn(*args)`` over ``reps`` calls, waiting for the result;
    one untimed call first when ``warm`` (compile)."""
    if warm:
        jax.block_until_ready(fn(*args))
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def best_times(calls, reps: int = 5) -> list[float]:
    """Best wall time (seconds) of each ``(fn, args)`` in ``calls``, over ``reps`` rounds that
    run every call once in turn (interleaved, so that the machine's drift between rounds hits
    all of them alike and their ratios stay comparable). No warm-up call."""
    best = [np.inf] * len(calls)
    for _ in range(reps):
        for i, (fn, args) in enumerate(calls):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def progress(msg: str) -> None:
    """A progress line on stderr (the tables go to stdout)."""
    print(f"  .. {msg}", file=sys.stderr, flush=True)
