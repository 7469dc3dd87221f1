"""The pair forces as a compiled CPU kernel (XLA FFI), beside the pure-JAX reference.

`Scene(pair_kernel="cpu")` computes the sphere-sphere forces and torques of
the lecture's law (`jaxrot.laws.SpringDashpotHaffWerner`) with the C++ loop in
`pair_forces.cc` instead of XLA's fused (N, K) array arithmetic. It evaluates
each pair once and adds it to both spheres (the dense list holds every pair in
both rows, and XLA's version evaluates both), skips empty slots and
non-touching pairs after the distance test, and keeps the per-pair
intermediates in registers (benchmarks/results/profile_step.md). The sums
come out in another order than the reference's: equal to roundoff.

Transforms: the kernel is wrapped in a `jax.custom_jvp` whose tangents are
those of the pure-JAX reference (`jaxrot.forces.lecture_pair_sums`, the same
functions `pair_kernel="jax"` runs), so `jit`, `vmap` (one call of the kernel
takes all members, in turn), `grad`, `jacfwd` and `jax.checkpoint` all work and give
the reference's derivatives. The tangent map is a primitive of its own,
linear in the tangents, whose transpose -- what reverse mode runs -- is a
second compiled loop over the touching pairs (`rows_vjp` in the C++ file):
`grad` never evaluates the reference, and the cotangents equal the
reference's `jax.vjp` to roundoff (tests/test_compiled.py). Forward mode
evaluates the reference's JVP; second derivatives go through the reference
too. The lecture's law's walls, gravity and everything else stay in JAX.

The same library rebuilds such a scene's neighbour list (`neighbor_rows`,
`neighbor_rows.cc`): the spheres counting-sorted into the list's cell grid,
each row searching the 27 cells around its sphere, in parts over XLA's
threads; the pairs and offsets of `jaxrot.neighbors.rebuild` to the last bit,
about 10x faster at 32k spheres. A step updates the list in place
(`neighbor_update`: the rows rebuilt only where a member needs it, with no
conditional around the call and no copy of the list), so under vmap each
member keeps its own rebuild decisions in one call.

The same library holds the kernel of LAMMPS' granular laws with their
history (`granular_forces.cc`, `jaxrot.compiled_granular`). `_kernels` is the
registry: one entry per law class, the kernel's own `unsupported`, its pair sums and
its sums over the walls' candidates (None for the lecture's law, whose walls stay
in pure JAX).
`Scene(pair_kernel="auto")` (the default) takes a kernel where `unsupported`
finds nothing against it.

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
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

from jaxrot import cache, compiled_granular, errors
from jaxrot.laws.lecture import ContactParams


SOURCES = tuple(pathlib.Path(__file__).with_name(name) for name in ("pair_forces.cc", "neighbor_rows.cc",
                                                                   "granular_forces.cc"))
HEADERS = (pathlib.Path(__file__).with_name("ffi_parts.h"),)  # included by the sources (part of the build's key)
TARGETS = {np.dtype(np.float32): "jaxrot_pair_forces_f32", np.dtype(np.float64): "jaxrot_pair_forces_f64"}
VJP_TARGETS = {np.dtype(np.float32): "jaxrot_pair_forces_vjp_f32", np.dtype(np.float64): "jaxrot_pair_forces_vjp_f64"}
_SYMBOLS = {
    "jaxrot_pair_forces_f32": "JaxrotPairForcesF32", "jaxrot_pair_forces_f64": "JaxrotPairForcesF64",
    "jaxrot_pair_forces_vjp_f32": "JaxrotPairForcesVjpF32", "jaxrot_pair_forces_vjp_f64": "JaxrotPairForcesVjpF64",
    "jaxrot_neighbor_rows_f32": "JaxrotNeighborRowsF32", "jaxrot_neighbor_rows_f64": "JaxrotNeighborRowsF64",
    "jaxrot_neighbor_update_f32": "JaxrotNeighborUpdateF32", "jaxrot_neighbor_update_f64": "JaxrotNeighborUpdateF64",
    **compiled_granular.SYMBOLS,
}
ROWS_TARGETS = {np.dtype(np.float32): "jaxrot_neighbor_rows_f32", np.dtype(np.float64): "jaxrot_neighbor_rows_f64"}
UPDATE_TARGETS = {np.dtype(np.float32): "jaxrot_neighbor_update_f32", np.dtype(np.float64): "jaxrot_neighbor_update_f64"}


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


def build(sources=SOURCES, cache_dir=None):
    """The kernel library compiled from `sources` (a path or several; cached by their text and the
    compiler); its path."""
    cxx = _compiler()
    include = jax.ffi.include_dir()
    flags = ["-O3", "-fno-math-errno", "-std=c++17", "-shared", "-fPIC", "-pthread", f"-I{include}"]
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
    sources = [sources] if isinstance(sources, (str, os.PathLike)) else list(sources)
    texts = [pathlib.Path(source).read_text() for source in (*sources, *HEADERS)]
    key = hashlib.sha256("\0".join([*texts, cxx, version, include, *flags]).encode()).hexdigest()[:16]
    library = pathlib.Path(cache_dir or _cache_dir()) / f"pair_forces-{key}.so"
    if not library.exists():
        library.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=library.parent) as tmp:
            out = pathlib.Path(tmp) / library.name
            result = subprocess.run([cxx, *flags, *map(str, sources), "-o", str(out)], capture_output=True, text=True)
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


def _kernels():
    """The compiled kernels, one entry per law class: (unsupported(law, species) -> a sentence or None,
    sums(scene, d, v, omega, idx, offset, params, history, dt) -> (force, torque, flags, history) of the
    pairs, and block_sums(scene, block, params, history, dt) -> the same of a block of candidates whose
    geometry is given (the walls'), or None where the walls stay in pure JAX)."""
    from jaxrot.laws import GranHistory, Granular, SpringDashpotHaffWerner

    return {SpringDashpotHaffWerner: (_lecture_unsupported, _lecture_sums, None),
            Granular: (compiled_granular.unsupported, _granular_sums, _granular_block_sums),
            GranHistory: (compiled_granular.unsupported, _granular_sums, _granular_block_sums)}


def _lecture_unsupported(law, species=None):
    if species is not None:
        return "pair_kernel='cpu' takes the lecture's law with one material (scalar parameters), not species"
    return None


def _lecture_sums(scene, d, v, omega, idx, offset, params, history, dt):
    from jaxrot.forces import lecture_pair_sums

    return (*pair_sums(lecture_pair_sums, scene, d, v, omega, idx, offset, params), history)


def _granular_sums(scene, d, v, omega, idx, offset, params, history, dt):
    from jaxrot.forces import reference_pair_sums

    return compiled_granular.pair_sums(reference_pair_sums, scene, d, v, omega, idx, offset, params, history, dt)


def _granular_block_sums(scene, block, params, history, dt):
    from jaxrot.forces import reference_block_sums

    return compiled_granular.block_sums(reference_block_sums, scene, block, params, history, dt)


def law_block_sums(scene, block, params, history, dt):
    """(force, torque (N, 3), the overlap flags, the new history) of a block of candidates with their
    geometry (`jaxrot.contacts.Contacts`, the walls') by the scene law's compiled kernel, or None where
    its kernel takes no blocks; dt: the step the history advances by, a number."""
    sums = _kernels()[type(scene.law)][2]
    return None if sums is None else sums(scene, block, params, history, dt)


def law_pair_sums(scene, d, v, omega, idx, offset, params, history, dt):
    """(force, torque (N, 3), the overlap flags, the new pair history) of the scene law's pairs by its
    compiled kernel (for a scene whose `pair_kernel` is "cpu"); history: the law's pair history;
    dt: the step it advances by, a number."""
    return _kernels()[type(scene.law)][1](scene, d, v, omega, idx, offset, params, history, dt)


def unsupported(law, species, lees_edwards):
    """Why no compiled kernel computes a scene with this law, species table and
    Lees-Edwards boundaries (a sentence), or None if one does."""
    kernel = _kernels().get(type(law))
    if kernel is None:
        return (f"pair_kernel='cpu' implements the lecture's law (SpringDashpotHaffWerner), pair granular "
                f"(Granular) and gran/*/history (GranHistory) only, not {law!r}")
    why = kernel[0](law, species)
    if why is not None:
        return why
    if lees_edwards is not None:
        return "pair_kernel='cpu' does not take Lees-Edwards boundaries (the pairs' image velocities)"
    backend = jax.default_backend()
    if backend != "cpu":
        return f"pair_kernel='cpu' runs on the CPU only, and this JAX computes on {backend!r}"
    return None


def check_available():
    """Raise a clear error on the host if the kernel cannot be built and loaded here."""
    load()


def _options(scene):
    """The kernel's static attributes for `scene`."""
    return dict(
        clamp=bool(scene.law.clamp_normal), friction=bool(scene.law.friction),
        contact_point=scene.contact_arm == "contact_point", max_overlap=np.float64(scene.max_overlap),
        dt=np.float64(scene.dt), unresolved_fraction=np.float64(errors.UNRESOLVED_FRACTION),
    )


def _params(params):
    return (params.k_n, params.gamma_n, params.gamma_t, params.mu)


def _inputs(scene, d, v, omega, idx, offset, params):
    """The arguments both kernels start with: d, v, omega, radius, idx, offset, then the four 0-d parameters."""
    scalars = (jnp.asarray(p, d.dtype).reshape(()) for p in params)
    return (d, v, omega, jnp.asarray(scene.radius, d.dtype), idx.astype(jnp.int32), offset.astype(d.dtype), *scalars)


def _kernel(scene, x, v, omega, idx, offset, params):
    shape = jax.ShapeDtypeStruct(x.shape, x.dtype)
    call = jax.ffi.ffi_call(
        TARGETS[np.dtype(x.dtype)], (shape, shape, jax.ShapeDtypeStruct((), jnp.int32)), vmap_method="broadcast_all"
    )  # under vmap one call takes every member (leading batch dimensions), as neighbor_rows does
    force, torque, overlap = call(*_inputs(scene, x, v, omega, idx, offset, _params(params)), **_options(scene))
    return force, torque, errors.from_overlap_bits(overlap)


def neighbor_rows(grid, x, active, box, reach, capacity):
    """The rows of a dense neighbour list rebuilt at x (N, 3) on the cell grid `grid`
    (`jaxrot.neighbors.CellGrid`) by the compiled loop (`neighbor_rows.cc`), for
    `jaxrot.neighbors.rebuild`: idx (N, capacity) int32 (N: empty), the pairs'
    offsets x_i - x_j (3, N, capacity) (0 where empty) and the most neighbours of a
    row (int32; above capacity the list overflowed). active: (N,) bool or None.
    The list carries no derivative (x is taken as a constant)."""
    n = x.shape[0]
    call = jax.ffi.ffi_call(
        ROWS_TARGETS[np.dtype(x.dtype)],
        (jax.ShapeDtypeStruct((n, capacity), jnp.int32), jax.ShapeDtypeStruct((3, n, capacity), x.dtype),
         jax.ShapeDtypeStruct((), jnp.int32)),
        vmap_method="broadcast_all",  # under vmap one call rebuilds every member's rows
    )
    return call(*_positions_and_active(x, active), **_grid_attrs(grid, box, reach))


def _positions_and_active(x, active):
    """The rows kernels' first two inputs: x as a constant, and active as int32 (all 1 for None)."""
    on = jnp.ones((x.shape[0],), jnp.int32) if active is None else jnp.asarray(active).astype(jnp.int32)
    return jax.lax.stop_gradient(x), on


def _grid_attrs(grid, box, reach):
    return dict(per_side=np.asarray(grid.per_side, np.int64), side=np.asarray(grid.side, np.float64),
                box=np.zeros(3) if box is None else np.asarray(box, np.float64), reach=np.float64(reach))


def neighbor_update(grid, x, active, forced, reference, idx, offset, box, reach, skin):
    """The list's rows (idx (N, K), offset (3, N, K)) and reference positions (N, 3) rebuilt at x
    where a sphere has moved more than skin/2 from its reference position (nearest image:
    `jaxrot.neighbors.needs_rebuild`'s test, computed in the kernel) or `forced` (a bool scalar) is
    set, and they fit; else left as they were, updated in place (`neighbor_rows.cc`,
    NeighborUpdate): no conditional and no copy of the list on the steps that need no rebuild.
    Returns (idx, offset, reference, the rebuilt rows' most neighbours (0 when not needed; above K
    the rows and reference were not taken), need (bool)). Under vmap, one call, each member by its
    own test. No derivative (as `neighbor_rows`)."""
    call = jax.ffi.ffi_call(
        UPDATE_TARGETS[np.dtype(x.dtype)],
        (jax.ShapeDtypeStruct(idx.shape, jnp.int32), jax.ShapeDtypeStruct(offset.shape, x.dtype),
         jax.ShapeDtypeStruct(x.shape, x.dtype), jax.ShapeDtypeStruct((), jnp.int32),
         jax.ShapeDtypeStruct((), jnp.int32)),
        vmap_method="broadcast_all", input_output_aliases={4: 0, 5: 1, 3: 2},
    )
    idx, offset, reference, most, need = call(
        *_positions_and_active(x, active), jnp.asarray(forced).astype(jnp.int32),
        jax.lax.stop_gradient(reference).astype(x.dtype), idx.astype(jnp.int32),
        jax.lax.stop_gradient(offset).astype(x.dtype), **_grid_attrs(grid, box, reach),
        moved2=np.float64((0.5 * skin) ** 2))
    return idx, offset, reference, most, need.astype(bool)


def pair_sums(reference, scene, d, v, omega, idx, offset, params):
    """`reference(scene, d, v, omega, idx, offset, params)` computed by the compiled kernel.

    reference: the pure-JAX pair sums the kernel reproduces
    (`jaxrot.forces.lecture_pair_sums`): force (N, 3), torque (N, 3) and the
    overlap flags (`jaxrot.errors` bits). d: the displacements since the list
    was built, offset: the list's pair offsets (`jaxrot.contacts.pair_contacts`);
    the offsets carry no derivative. Derivatives are the reference's.
    """
    # the scene goes in as a weak handle: JAX's caches keep static arguments and primitive parameters
    return _pair_sums(reference, cache.scene_ref(scene), d, v, omega, idx, jax.lax.stop_gradient(offset), params)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _pair_sums(reference, scene, x, v, omega, idx, offset, params):
    return _kernel(scene(), x, v, omega, idx, offset, params)


@_pair_sums.defjvp
def _pair_sums_jvp(reference, scene, primals, tangents):
    x, v, omega, idx, offset, params = primals
    tx, tv, tomega, _, _, tparams = tangents
    flat = (x, v, omega, idx, offset, *_params(params))
    t_force, t_torque = pair_tangents_p.bind(
        *flat, tx, tv, tomega, *_params(tparams), scene=scene, reference=reference
    )
    flags_tangent = np.zeros((), jax.dtypes.float0)
    return _pair_sums(reference, scene, *primals), (t_force, t_torque, flags_tangent)


# Reverse mode through the kernel. Both primitives take the primals flat,
# (d, v, omega, idx, offset, k_n, gamma_n, gamma_t, mu) (idx and offset carry no derivative), then
#   pair_tangents_p:   the tangents (tx, tv, tomega, t_k_n, ..., t_mu) -> (t_force, t_torque),
#   pair_cotangents_p: the cotangents (g_force, g_torque) -> (g_x, g_v, g_omega, g_k_n, ..., g_mu),
# each linear in what follows the primals and the transpose of the other. The
# first is evaluated by the reference's JVP, the second by the compiled reverse
# loop; derivatives of either (second order) are the reference's. Under vmap
# both run once per member (`_sequential`). Their `scene` parameter is the
# scene's weak handle (`jaxrot.cache.SceneRef`; call it for the scene).
_N_PRIMALS = 9
_FIXED = (3, 4)  # idx, offset
pair_tangents_p = Primitive("jaxrot_pair_tangents")
pair_cotangents_p = Primitive("jaxrot_pair_cotangents")
pair_tangents_p.multiple_results = pair_cotangents_p.multiple_results = True


def _reference_of(reference, scene, idx, offset):
    """The reference's (force, torque) as a function of the differentiable primals."""

    def f(x, v, omega, *params):
        return tuple(reference(scene(), x, v, omega, idx, offset, ContactParams(*params))[:2])

    return f


def _tangents_by_reference(*args, scene, reference):
    x, v, omega, idx, offset, *params = args[:_N_PRIMALS]
    primals = (x, v, omega, *params)
    tangents = tuple(jnp.asarray(t, p.dtype) for t, p in zip(args[_N_PRIMALS:], primals))
    return list(jax.jvp(_reference_of(reference, scene, idx, offset), primals, tangents)[1])


def _cotangents_by_reference(*args, scene, reference):
    x, v, omega, idx, offset, *params = args[:_N_PRIMALS]
    _, vjp = jax.vjp(_reference_of(reference, scene, idx, offset), x, v, omega, *params)
    return list(vjp(tuple(args[_N_PRIMALS:])))


def _cotangents_by_kernel(*args, scene, reference):
    x, v, omega, idx, offset, *params = args[:_N_PRIMALS]
    g_force, g_torque = args[_N_PRIMALS:]
    scene = scene()
    dtype = x.dtype
    shape = jax.ShapeDtypeStruct(x.shape, dtype)
    call = jax.ffi.ffi_call(VJP_TARGETS[np.dtype(dtype)], (shape, shape, shape, jax.ShapeDtypeStruct((4,), dtype)))
    g_x, g_v, g_omega, g_params = call(
        *_inputs(scene, x, v, omega, idx, offset, params), g_force.astype(dtype), g_torque.astype(dtype),
        **_options(scene),
    )
    return [g_x, g_v, g_omega, *(g_params[k].reshape(jnp.shape(p)).astype(p.dtype) for k, p in enumerate(params))]


def _avals_like(*arrays):
    return [jax.core.ShapedArray(a.shape, a.dtype) for a in arrays]


def _transpose(to, cts, *args, scene, reference):
    """Transpose of one primitive in what follows the primals: a bind of the other."""
    primals, linear = args[:_N_PRIMALS], args[_N_PRIMALS:]
    if all(type(c) is ad.Zero for c in cts):
        return [None] * len(args)
    cts = [ad.instantiate_zeros(c) for c in cts]
    out = to.bind(*primals, *cts, scene=scene, reference=reference)
    return [None] * _N_PRIMALS + [o if ad.is_undefined_primal(a) else None for o, a in zip(out, linear)]


def _jvp_by_reference(fun):
    """JVP rule of a primitive evaluated by the pure-JAX `fun` (second derivatives)."""

    def rule(primals, tangents, **params):
        idx, offset = (primals[k] for k in _FIXED)
        floats = tuple(primals[:3]) + tuple(primals[5:])
        t_floats = tuple(ad.instantiate_zeros(t) for t in tuple(tangents[:3]) + tuple(tangents[5:]))
        out, t_out = jax.jvp(lambda *a: fun(*a[:3], idx, offset, *a[3:], **params), floats, t_floats)
        return list(out), list(t_out)

    return rule


def _sequential(primitive):
    """Batching rule: the primitive once per member (a `lax.map`), batch axis first."""

    def rule(args, dims, **params):
        mapped = [d is not None for d in dims]
        members = [jnp.moveaxis(a, d, 0) for a, d in zip(args, dims) if d is not None]

        def one(sliced):
            it = iter(sliced)
            return primitive.bind(*(next(it) if m else a for a, m in zip(args, mapped)), **params)

        out = jax.lax.map(one, members)
        return out, [0] * len(out)

    return rule


pair_tangents_p.def_impl(_tangents_by_reference)
pair_tangents_p.def_abstract_eval(lambda *args, **_: _avals_like(args[0], args[0]))
mlir.register_lowering(pair_tangents_p, mlir.lower_fun(_tangents_by_reference, multiple_results=True))
ad.primitive_transposes[pair_tangents_p] = functools.partial(_transpose, pair_cotangents_p)
ad.primitive_jvps[pair_tangents_p] = _jvp_by_reference(_tangents_by_reference)
batching.primitive_batchers[pair_tangents_p] = _sequential(pair_tangents_p)

pair_cotangents_p.def_impl(_cotangents_by_kernel)
pair_cotangents_p.def_abstract_eval(lambda *args, **_: _avals_like(args[0], args[0], args[0], *args[5:_N_PRIMALS]))
mlir.register_lowering(pair_cotangents_p, mlir.lower_fun(_cotangents_by_kernel, multiple_results=True), platform="cpu")
ad.primitive_transposes[pair_cotangents_p] = functools.partial(_transpose, pair_tangents_p)
ad.primitive_jvps[pair_cotangents_p] = _jvp_by_reference(_cotangents_by_reference)
batching.primitive_batchers[pair_cotangents_p] = _sequential(pair_cotangents_p)
