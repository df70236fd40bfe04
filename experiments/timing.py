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


def progress(msg: str) -> None:
    """A progress line on stderr (the tables go to stdout)."""
    print(f"  .. {msg}", file=sys.stderr, flush=True)
