"""Tests run in float64 unless a test asks for float32 explicitly.

The run's processes (pytest-xdist's workers and the notebooks' kernels) share
one persistent compilation cache, made afresh for the run and removed after it,
so a program that several tests build alike (same scene sizes, law and dt) is
compiled once. Set JAX_COMPILATION_CACHE_DIR to keep one of your own instead.

With pytest-xdist, each worker (and the notebooks' kernels it starts) keeps to its own
share of the CPUs: on a 2-core machine with `-n 2`, XLA's threads of one worker no
longer contend with the other's (the small scenes run faster on one core than on two).
The notebooks, the longest items, are collected first: xdist hands them to the first
worker in its first batch, so none of them starts late and runs alone at the end.

The tests' processes compile far more than they run (XLA's backend compile took ~800 s of the
~1000 s the in-process tests took on 2 cores), so they run XLA's backend at optimization level 0,
as do the subprocesses they start (which then compile alike: the CLI's resumed run is compared
bit for bit with the test's). Its numbers differ from the default's in the last bits (no fused
multiply-adds). The notebooks' kernels, long runs, keep the flags as given (tests/test_notebooks.py),
so they share no cache entries with the tests (JAX's cache key holds the flags). A level the run is
given in XLA_FLAGS is kept.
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
if "JAXROT_NOTEBOOK_XLA_FLAGS" not in os.environ:  # the run's first process: keep the flags as given
    _given = os.environ["JAXROT_NOTEBOOK_XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "")
    if "--xla_backend_optimization_level" not in _given:  # XLA takes the last of a flag given twice
        os.environ["XLA_FLAGS"] = f"{_given} --xla_backend_optimization_level=0".strip()


def _pin_worker():
    """Keep xdist worker i to every count-th of this process's CPUs from the i-th, if there is one CPU per worker
    at least (a worker that replaces a crashed one, gw{count} on, takes the share of i mod count)."""
    worker, count = os.environ.get("PYTEST_XDIST_WORKER", ""), int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if not worker.startswith("gw") or count < 2 or not hasattr(os, "sched_setaffinity"):
        return
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) >= count:
        os.sched_setaffinity(0, cpus[int(worker[2:]) % count::count])


_pin_worker()  # before XLA sizes its thread pool

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


def pytest_collection_modifyitems(items):
    # the longest items first (see above)
    items.sort(key=lambda item: item.path.name != "test_notebooks.py")
