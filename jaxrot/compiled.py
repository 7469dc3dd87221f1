"""The pair forces as a compiled CPU kernel (XLA FFI), beside the pure-JAX reference.

`Scene(pair_kernel="cpu")` computes the sphere-sphere forces and torques of
the lecture's law (`jaxrot.laws.SpringDashpotHaffWerner`) with the C++ loop in
`pair_forces.cc` instead of XLA's fused (N, K) array arithmetic. It evaluates
each pair once and adds it to both spheres (the dense list holds every pair in
both rows, and XLA's version evaluates both), skips empty slots and
non-touching pairs after the distance test, and keeps the per-pair
intermediates in registers (benchmarks/results/profile_step.md). The sums
come out in another order than the reference's: equal to roundoff.

Transforms: the kernel is wrapped in a `jax.custom_jvp` whose rule is the
JVP of the pure-JAX reference (`jaxrot.forces.lecture_pair_sums`, the same
functions the default `pair_kernel="jax"` runs), so `jit`, `vmap` (the kernel runs once per
member), `grad`, `jacfwd` and `jax.checkpoint` all work and give the
reference's derivatives; only the primal values come from the kernel.
Gradients therefore cost about what they cost with "jax". Walls, gravity and
everything else stay in JAX.

The kernel is built on first use with the C++ compiler ($CXX, else g++ or
c++) against the FFI headers shipped with jaxlib, into a cache folder
($JAXROT_CACHE, else ~/.cache/jaxrot), keyed by the source and the compiler.
"""

import ctypes
import functools
import hashlib
import os
import pathlib
import shutil
import subprocess
import tempfile

import jax
import jax.numpy as jnp
import numpy as np


SOURCE = pathlib.Path(__file__).with_name("pair_forces.cc")
TARGETS = {np.dtype(np.float32): "jaxrot_pair_forces_f32", np.dtype(np.float64): "jaxrot_pair_forces_f64"}
_SYMBOLS = {"jaxrot_pair_forces_f32": "JaxrotPairForcesF32", "jaxrot_pair_forces_f64": "JaxrotPairForcesF64"}


class KernelBuildError(RuntimeError):
    """The compiled pair kernel could not be built or loaded."""


def _compiler():
    for name in (os.environ.get("CXX"), "g++", "c++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    raise KernelBuildError(
        "Scene(pair_kernel='cpu') needs a C++ compiler to build its kernel and none was found "
        "(set $CXX, or install g++); or use pair_kernel='jax', the pure-JAX forces."
    )


def _cache_dir():
    return pathlib.Path(os.environ.get("JAXROT_CACHE") or pathlib.Path.home() / ".cache" / "jaxrot")


def build(source=SOURCE, cache_dir=None):
    """The kernel library compiled from `source` (cached by source and compiler); its path."""
    cxx = _compiler()
    include = jax.ffi.include_dir()
    flags = ["-O3", "-fno-math-errno", "-std=c++17", "-shared", "-fPIC", "-pthread", f"-I{include}"]
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
    text = pathlib.Path(source).read_text()
    key = hashlib.sha256("\0".join([text, cxx, version, include, *flags]).encode()).hexdigest()[:16]
    library = pathlib.Path(cache_dir or _cache_dir()) / f"pair_forces-{key}.so"
    if not library.exists():
        library.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=library.parent) as tmp:
            out = pathlib.Path(tmp) / library.name
            result = subprocess.run([cxx, *flags, str(source), "-o", str(out)], capture_output=True, text=True)
            if result.returncode != 0:
                raise KernelBuildError(
                    f"building the pair kernel failed ({cxx} exited with {result.returncode}); use "
                    f"pair_kernel='jax' or fix the compiler setup. Compiler output:\n{result.stderr[-4000:]}"
                )
            os.replace(out, library)  # atomic: a concurrent build never sees a half-written library
    return library


@functools.cache
def load():
    """Build (once per source and compiler) and register the kernel with XLA; returns the library path."""
    library = build()
    lib = ctypes.cdll.LoadLibrary(str(library))
    for target, symbol in _SYMBOLS.items():
        jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return library


def check_available():
    """Raise a clear error on the host if Scene(pair_kernel='cpu') cannot run here."""
    backend = jax.default_backend()
    if backend != "cpu":
        raise ValueError(
            f"pair_kernel='cpu' runs on the CPU only, and this JAX computes on {backend!r}; "
            "use pair_kernel='jax' (the pure-JAX forces run on every backend)."
        )
    load()


def _kernel(scene, x, v, omega, idx, params):
    dtype = np.dtype(x.dtype)
    box = (1.0, 1.0, 1.0) if scene.box is None else tuple(float(b) for b in scene.box)
    shape = jax.ShapeDtypeStruct(x.shape, x.dtype)
    call = jax.ffi.ffi_call(
        TARGETS[dtype], (shape, shape, jax.ShapeDtypeStruct((), jnp.int32)), vmap_method="sequential"
    )
    scalar = lambda p: jnp.asarray(p, x.dtype).reshape(())  # noqa: E731
    force, torque, too_deep = call(
        x, v, omega, jnp.asarray(scene.radius, x.dtype), idx.astype(jnp.int32),
        scalar(params.k_n), scalar(params.gamma_n), scalar(params.gamma_t), scalar(params.mu),
        periodic=scene.box is not None, box_x=np.float64(box[0]), box_y=np.float64(box[1]),
        box_z=np.float64(box[2]), clamp=bool(scene.law.clamp_normal), friction=bool(scene.law.friction),
        contact_point=scene.contact_arm == "contact_point", max_overlap=np.float64(scene.max_overlap),
    )
    return force, torque, too_deep > 0


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def pair_sums(reference, scene, x, v, omega, idx, params):
    """`reference(scene, x, v, omega, idx, params)` computed by the compiled kernel.

    reference: the pure-JAX pair sums the kernel reproduces
    (`jaxrot.forces.lecture_pair_sums`): force (N, 3), torque (N, 3) and the
    too-deep flag. Derivatives are the reference's.
    """
    return _kernel(scene, x, v, omega, idx, params)


@pair_sums.defjvp
def _pair_sums_jvp(reference, scene, primals, tangents):
    _, tangents_out = jax.jvp(functools.partial(reference, scene), primals, tangents)
    return pair_sums(reference, scene, *primals), tangents_out
