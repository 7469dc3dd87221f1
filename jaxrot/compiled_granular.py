"""LAMMPS' granular laws as a compiled CPU kernel, beside their pure-JAX reference: pair granular
(`jaxrot.laws.Granular`) and gran/hooke/history, gran/hertz/history (`jaxrot.laws.GranHistory`).

The kernel (`granular_forces.cc`, in the library `jaxrot.compiled` builds)
evaluates every slot of the dense neighbour list with its history, as the
reference (`jaxrot.forces.reference_pair_sums`) does, in one loop over rows
that keeps each pair's intermediates in registers and skips empty and
non-touching slots: the same forces, torques and histories to roundoff.

The walls' candidates take the same law in a second handler of the same
file (`block_sums`): their geometry (`jaxrot.contacts.Contacts`, (N, W)) is
computed in JAX, by each wall primitive, and the kernel evaluates the law on
it and sums over the walls, against `jaxrot.forces.reference_block_sums`.

Derivatives are the reference's: each kernel is wrapped in a `jax.custom_jvp`
whose rule is `jax.jvp` of the reference, primals and tangents, so `grad`,
`jacfwd`, `vmap` (one kernel call takes every member) and `jax.checkpoint`
work and give the "jax" path's derivatives at the "jax" path's cost: a
differentiated run evaluates the reference and not the kernel, so only
forward runs gain the kernel's speed.

Species tables (`jaxrot.materials`) are the kernel's too: it takes the
law's parameters as one row per species pair and each candidate's row.
`unsupported(law, species)` says which options stay in pure JAX: the JKR neck (a
contact past touching) and the smoothed caps.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxrot import cache, errors
from jaxrot.laws.base import param_names
from jaxrot.laws.gran import GranHistory, GranParams
from jaxrot.laws.granular import GranularParams
from jaxrot.vector import Vec3

TARGETS = {np.dtype(np.float32): "jaxrot_granular_forces_f32", np.dtype(np.float64): "jaxrot_granular_forces_f64"}
BLOCK_TARGETS = {np.dtype(np.float32): "jaxrot_granular_block_f32", np.dtype(np.float64): "jaxrot_granular_block_f64"}
SYMBOLS = {"jaxrot_granular_forces_f32": "JaxrotGranularForcesF32", "jaxrot_granular_forces_f64": "JaxrotGranularForcesF64",
           "jaxrot_granular_block_f32": "JaxrotGranularBlockF32", "jaxrot_granular_block_f64": "JaxrotGranularBlockF64"}

# each option's code in granular_forces.cc
CODES = dict(
    normal={"hooke": 0, "hertz": 1, "hertz/material": 2, "dmt": 3},
    damping={"velocity": 0, "mass_velocity": 1, "viscoelastic": 2, "tsuji": 3},
    tangential={"linear_nohistory": 0, "linear_history": 1, "mindlin": 2, "mindlin_rescale": 3},
    rolling={"none": 0, "sds": 1, "constant": 2, "epsd2": 3},
    twisting={"none": 0, "sds": 1, "marshall": 2},
)
# the kernel's eight history buffers: (the law's history key, the Vec3 component or None for a scalar)
HISTORY = (("shear", 0), ("shear", 1), ("shear", 2), ("a_prev", None), ("roll", 0), ("roll", 1), ("roll", 2),
           ("twist", None))
PARAMS = param_names(GranularParams)  # the columns of the kernel's table (a row per species pair), pair granular
GRAN_PARAMS = param_names(GranParams)  # (gran/*/history)


def unsupported(law, species=None):
    """Why the kernel cannot compute `law`'s pairs (a sentence), or None. It takes species
    (`jaxrot.materials`' (S, S) tables), so `species` does not matter."""
    if isinstance(law, GranHistory):
        return None
    for name, codes in CODES.items():
        if getattr(law, name) not in codes:
            return f"pair_kernel='cpu' does not implement pair granular's {name} {getattr(law, name)!r}"
    if law.smoothing:
        return "pair_kernel='cpu' implements pair granular's exact caps, not smoothing > 0"
    return None


def pair_sums(reference, scene, d, v, omega, idx, offset, params, history, dt):
    """`reference(scene, d, v, omega, idx, offset, params, history, dt)` -- force, torque (N, 3), the
    overlap flags and the new pair history -- computed by the compiled kernel, for a `Granular` law
    that `unsupported` accepts or a `GranHistory`. dt: the step the history advances by, a number (0: the setup's
    forces, which do not advance it). Derivatives are the reference's."""
    return _pair_sums(reference, cache.scene_ref(scene), float(dt), d, v, omega, idx, jax.lax.stop_gradient(offset),
                      params, history)


def _options(scene, dt, wall=False):
    law = scene.law
    if isinstance(law, GranHistory):  # a Cundall-Strack spring (the kernel's own branch for it)
        models = dict(law=1, normal=CODES["normal"][law.normal], damping=0, tangential=1, rolling=0, twisting=0)
        material = False
    else:
        models = dict(law=0, **{name: codes[getattr(law, name)] for name, codes in CODES.items()})
        material = law.kt_from_material
    return dict(
        **{name: np.int64(code) for name, code in models.items()},
        kt_from_material=bool(material), limit_damping=bool(law.limit_damping),
        contact_point=scene.contact_arm == "contact_point", update=dt != 0, wall=bool(wall),
        max_overlap=np.float64(scene.max_overlap), flag_dt=np.float64(scene.dt),
        unresolved_fraction=np.float64(errors.UNRESOLVED_FRACTION),
    )


def _call(target, inputs, scene, dt, params, history, n, pair=None, wall=False):
    """(force, torque (N, 3), the overlap flags, the new history) from kernel `target` called with its own
    `inputs`, then the law's params as a table per species pair, each candidate's pair (`pair`, int32, its
    row a S + b in the table for species a and b; None without species), dt and history (updated in place)
    and the options."""
    if isinstance(history, Vec3):  # GranHistory's history: its shear displacement alone
        force, torque, flags, new = _call(target, inputs, scene, dt, params, {"shear": history}, n, pair, wall)
        return force, torque, flags, new["shear"]
    dtype = inputs[0].dtype
    empty = jnp.zeros((0,), dtype)
    buffers = [empty if key not in history else jnp.asarray(history[key] if part is None else history[key][part], dtype)
               for key, part in HISTORY]
    names = GRAN_PARAMS if isinstance(scene.law, GranHistory) else PARAMS
    s = 1 if pair is None else scene.n_species
    # (S S, P): each leaf a scalar or an (S, S) table (jaxrot.materials), one row per species pair
    table = jnp.stack([jnp.broadcast_to(jnp.asarray(getattr(params, name), dtype), (s, s)).reshape(s * s)
                       for name in names], axis=-1)
    pair = jnp.zeros((0,), jnp.int32) if pair is None else pair.astype(jnp.int32)
    shape = jax.ShapeDtypeStruct((n, 3), dtype)
    used = [k for k, (key, _) in enumerate(HISTORY) if key in history]
    first = len(inputs) + 3  # the first history buffer's argument (after the table, the pairs and dt)
    call = jax.ffi.ffi_call(
        target[np.dtype(dtype)],
        (shape, shape, jax.ShapeDtypeStruct((), jnp.int32), *(jax.ShapeDtypeStruct(b.shape, dtype) for b in buffers)),
        vmap_method="broadcast_all",  # under vmap one call takes every member (leading batch dimensions)
        input_output_aliases={first + k: 3 + k for k in used},  # the history updated in place
    )
    force, torque, overlap, *out = call(*inputs, table, pair, jnp.asarray(dt, dtype), *buffers,
                                        **_options(scene, dt, wall))
    out = dict(zip(HISTORY, out))
    new = {key: Vec3(*(out[key, c] for c in range(3))) if isinstance(value, Vec3) else out[key, None]
           for key, value in history.items()}
    return force, torque, errors.from_overlap_bits(overlap), new


def _kernel(scene, dt, d, v, omega, idx, offset, params, history):
    dtype = d.dtype
    inputs = (d, v, omega, jnp.asarray(scene.radius, dtype), idx.astype(jnp.int32), offset.astype(dtype),
              jnp.asarray(scene.mass, dtype))
    pair = None
    if scene.species is not None:  # each slot's species pair (an empty slot's partner: the last sphere, unread)
        species = jnp.asarray(scene.species, jnp.int32)
        pair = species[:, None] * scene.n_species + species[jnp.minimum(idx, d.shape[0] - 1)]
    return _call(TARGETS, inputs, scene, dt, params, history, d.shape[0], pair)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _pair_sums(reference, scene, dt, d, v, omega, idx, offset, params, history):
    return _kernel(scene(), dt, d, v, omega, idx, offset, params, history)


@_pair_sums.defjvp
def _pair_sums_jvp(reference, scene, dt, primals, tangents):
    d, v, omega, idx, offset, params, history = primals
    td, tv, tomega, _, _, tparams, thistory = tangents

    def f(d, v, omega, params, history):
        return reference(scene(), d, v, omega, idx, offset, params, history, dt)

    # the primals too are the reference's (equal to the kernel's to roundoff): a differentiated step
    # evaluates the reference once, as the pure-JAX path's does, and not the kernel besides
    primal, (t_force, t_torque, _, t_history) = jax.jvp(f, (d, v, omega, params, history),
                                                        (td, tv, tomega, tparams, thistory))
    return primal, (t_force, t_torque, np.zeros((), jax.dtypes.float0), t_history)


def block_sums(reference, scene, block, params, history, dt):
    """`reference(scene, block, params, history, dt)` -- force, torque (N, 3), the overlap flags and the
    new history of a block of candidates whose geometry is given (`jaxrot.contacts.Contacts`, (N, C): the
    walls') -- computed by the compiled kernel, for the laws `pair_sums` takes. Derivatives are the
    reference's."""
    return _block_sums(reference, cache.scene_ref(scene), float(dt), block, params, history)


def _block_kernel(scene, dt, block, params, history):
    dtype = block.overlap.dtype
    shape = block.overlap.shape

    def scalar(a):
        return jnp.broadcast_to(jnp.asarray(a, dtype), shape)

    def vector(a):
        return jnp.stack([scalar(c) for c in a])

    inputs = (vector(block.normal), vector(block.v_ij), vector(block.spin), vector(block.omega_ij),
              jnp.where(block.mask, scalar(block.overlap), 0.0),  # the kernel's contacts: overlap > 0
              scalar(block.arm), scalar(block.radius_i), scalar(block.radius_eff), scalar(block.mass_eff),
              scalar(block.size))
    pair = None if block.species_i is None else jnp.broadcast_to(
        block.species_i * scene.n_species + block.species_j, shape)
    return _call(BLOCK_TARGETS, inputs, scene, dt, params, history, shape[0], pair, wall=block.wall)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _block_sums(reference, scene, dt, block, params, history):
    return _block_kernel(scene(), dt, block, params, history)


@_block_sums.defjvp
def _block_sums_jvp(reference, scene, dt, primals, tangents):
    # as _pair_sums_jvp: the reference's primals and tangents
    def f(block, params, history):
        return reference(scene(), block, params, history, dt)

    primal, (t_force, t_torque, _, t_history) = jax.jvp(f, primals, tangents)
    return primal, (t_force, t_torque, np.zeros((), jax.dtypes.float0), t_history)
