"""Test session setup: float64 on, and two settings that only make XLA's compiles cheaper (about
90% of the suite's time is XLA compiling; each test traces its own functions and shapes):

- LLVM at -O0 (``--xla_backend_optimization_level=0`` in XLA_FLAGS, set here before JAX starts,
  unless XLA_FLAGS already names a level: ``XLA_FLAGS=--xla_backend_optimization_level=2`` runs
  the suite at XLA's default). Same HLO, same kernels, unoptimized machine code; no fast-math at
  either level. Whole suite on the 2-core VM: 757 s (the cache alone) -> 627 s (both). The
  subprocesses the experiments' tests start inherit it; the benchmarks themselves (``python -m
  experiments.bench``) run at the default.
- A persistent compilation cache in a temporary directory shared by the xdist workers of one run
  and removed at its end, so an executable one worker (or test) compiled is read back by the
  other instead of compiled again (about 95 of 1500 compiles in a run; JAXLIMITS_TEST_CACHE_DIR
  names a directory to keep instead). Set through jax.config, so the experiments' fresh
  processes (which time compiles) do not see it.
"""

import atexit
import os
import shutil
import tempfile

if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()
if "JAXLIMITS_TEST_CACHE_DIR" not in os.environ:  # the first process of the run (xdist's controller)
    os.environ["JAXLIMITS_TEST_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxlimits-xla-cache-")
    atexit.register(shutil.rmtree, os.environ["JAXLIMITS_TEST_CACHE_DIR"], ignore_errors=True)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAXLIMITS_TEST_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

DTYPES = [np.float32, np.float64]


@pytest.fixture(params=DTYPES, ids=["f32", "f64"])
def dtype(request):
    return request.param
