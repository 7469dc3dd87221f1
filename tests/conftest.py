"""Tests run in float64 unless a test asks for float32 explicitly.

The run's processes (pytest-xdist's workers and the notebooks' kernels) share
one persistent compilation cache, made afresh for the run and removed after it,
so a program that several tests build alike (same scene sizes, law and dt) is
compiled once. Set JAX_COMPILATION_CACHE_DIR to keep one of your own instead.
"""

import atexit
import os
import shutil
import tempfile

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # the first process of the run (xdist's controller) makes it
    _cache = tempfile.mkdtemp(prefix="jaxrot-tests-jit-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
# cache every program: the tests' many small ones add up
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
