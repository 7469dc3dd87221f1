"""Ensembles: many members of one `Scene` stepped together, batched with `vmap`, sharded over devices.

A member is one simulation of the shared scene. An ensemble carries the members
along a leading axis of size B: a batched `State` has x of shape (B, N, 3),
step and error of shape (B,), and so on (`stack_states` builds one from
`scene.init` results); batched `ContactParams` have leaves of shape (B,), and
a scalar leaf is shared by all members. Either side may be unbatched: one
state with B parameter sets is a parameter sweep, B states with one parameter
set are B initial conditions.

The step is vmapped; its neighbour-list update keeps its rebuild decision per
member under `vmap` (`jaxrot.neighbors.update`, `jaxrot.batching.per_member`:
on a CPU the members' rebuilds run one after another, each behind its own
`lax.cond`, so a member rebuilds exactly when it would alone), as it does for a
plain `jax.vmap` of `jaxrot.make_step`'s step. What this module adds: the host
driver (`run`), one shared neighbour-list capacity for members of a free-space
scene (`stack_states`), grouping and sharding. Members are stepped in groups
(`group_size`): vmapped within a group, one group after another, so that a
group's arrays stay in cache on a CPU; on a GPU one group of all members fills
the device.

- `rollout(scene, states, params, n_steps)`: pure `lax.scan`s, differentiable.
- `run(scene, states, params, n_steps)`: host driver with overflow recovery.
- `shard(states, params)`: place the batch axis over devices (a 1-D mesh "batch").
"""


import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxrot import cache, errors, pool
from jaxrot import neighbors as nlist
from jaxrot.errors import SimulationError
from jaxrot.simulate import (
    Trajectory, _check_count, _check_every, _chunk, _more_head_room, _remap_history,
    _guarded_step, over_frames, warn_flags,
)
from jaxrot.laws.base import is_params, param_names
from jaxrot.state import State


class EnsembleError(SimulationError):
    """A member of an ensemble run raised an error flag.

    Attributes:
      members: indices of the members that raised a flag.
      error: the flags of the first of them.
      state: the last good batched state, where every member is good: the
        start of the chunk in which the flag was raised.
      trajectory: the frames recorded up to that state (None if none asked for).
    """

    def __init__(self, member_errors, member_steps, state, trajectory, dt):
        self.members = [int(i) for i in np.flatnonzero(member_errors)]
        first = self.members[0]
        self.error = int(member_errors[first])
        self.state = state
        self.trajectory = trajectory
        step = int(member_steps[first])
        RuntimeError.__init__(
            self,
            f"ensemble member {first} stopped at step {step} (t = {step * dt:.6g}, dt = {dt:g}): "
            f"{errors.describe(self.error)}; members with errors: {self.members}. The exception's "
            f".state holds the last good batched state (step {int(np.max(np.asarray(state.step)))}).",
        )


def member(tree, i):
    """Member i of a batched State, ContactParams or Trajectory (leading axis removed; scalars pass)."""
    return jax.tree_util.tree_map(lambda a: a[i] if jnp.ndim(a) else a, tree)


# ---- shared neighbour lists ---------------------------------------------------


def _shared_neighbors(scene, x, extra_capacity=0, active=None, steps=None):
    """Neighbour lists for the members' positions x (B, N, 3), all with one capacity and one domain.

    In free space the cell grid is fitted to the positions of all members (so
    their static parts agree); the capacities are the largest any member gets
    (they differ only for a measured capacity, `Scene(capacity_multiplier=...)`),
    plus `extra_capacity` slots per sphere and per cell.
    """
    x = np.asarray(x)
    like = _corners(x, scene, active)
    own = [nlist.capacities(scene, xm, like=like, active=None if active is None else active[i])
           for i, xm in enumerate(x)]
    k = max(c[0] for c in own) + extra_capacity
    c = None if own[0][1] is None else max(c[1] for c in own) + extra_capacity
    return _lists_at(scene, x, k, c, active, steps)


def _corners(x, scene=None, active=None):
    """Two corners of the members' positions x (B, N, 3): the free-space grid's domain for them all; with
    `active` (B, N) (a pool), of what each member's grid must span (`jaxrot.pool.span`)."""
    if active is not None:
        x = np.concatenate([pool.span(scene, xm, am) for xm, am in zip(np.asarray(x), np.asarray(active))])[None]
    return np.stack([x.min(axis=(0, 1)), x.max(axis=(0, 1))])


def _lists_at(scene, x, capacity, cell_capacity, active=None, steps=None):
    """The members' lists built at x (B, N, 3), with these capacities, on one grid for all members; with
    `active` (B, N) (a scene's pool), of each member's active spheres; with `steps` (B,), each at its step
    (Lees-Edwards images slide with it; default 0)."""
    first = None if active is None else active[0]
    template = nlist.allocate(scene, x[0], capacity=capacity, cell_capacity=cell_capacity,
                              like=_corners(x, scene, active), active=first)
    steps = jnp.zeros(len(x), jnp.int32) if steps is None else jnp.asarray(steps, jnp.int32)
    if active is None:
        return jax.vmap(lambda xm, sm: nlist.rebuild_now(scene, template, xm, step=sm))(jnp.asarray(x), steps)
    return jax.vmap(lambda xm, am, sm: nlist.rebuild_now(scene, template, xm, am, sm))(jnp.asarray(x),
                                                                                       jnp.asarray(active), steps)


def _with_neighbors(scene, states, neighbors):
    history = jax.vmap(lambda h, old, new: _remap_history(scene, h, old, new))(
        states.history, states.neighbors.idx, neighbors.idx
    )
    return states.replace(neighbors=neighbors, history=history)


def stack_states(scene, states, extra_capacity=0):
    """One batched `State` from a sequence of B member states of `scene` (from `scene.init`).

    The members' neighbour lists are reallocated with one shared capacity (the
    largest any member needs, plus `extra_capacity` slots per sphere: head-room
    for `rollout`, which cannot grow the list), so that they stack.
    """
    states = list(states)
    if not states:
        raise ValueError("stack_states got no states; give a list of scene.init(...) results.")
    for i, s in enumerate(states):
        if not isinstance(s, State):
            raise ValueError(f"states[{i}] is a {type(s).__name__}; give State objects from scene.init(x, ...).")
        if s.x.shape != (scene.n, 3) or s.x.dtype != states[0].x.dtype:
            raise ValueError(
                f"states[{i}] has x of shape {s.x.shape} and dtype {s.x.dtype}; every member must have "
                f"shape ({scene.n}, 3) and dtype {states[0].x.dtype} (use scene.init on this scene)."
            )
    active = None if states[0].pool is None else np.stack([np.asarray(s.pool.active) for s in states])
    neighbors = _shared_neighbors(scene, np.stack([np.asarray(s.x) for s in states]), extra_capacity, active,
                                  np.stack([np.asarray(s.step) for s in states]))
    members = [
        s.replace(
            neighbors=None,
            history=_remap_history(scene, s.history, s.neighbors.idx, neighbors.idx[i]),
        )
        for i, s in enumerate(states)
    ]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *members)
    return stacked.replace(neighbors=neighbors)


# ---- batch axes ---------------------------------------------------------------


def _batch_size(states, params, tables=False):
    """B, from the batched sides, after checking that they agree (with `tables`, a scene with species: a leaf
    of rank 2 is one (S, S) table, of rank 3 a batch of them)."""
    if not isinstance(states, State):
        raise ValueError(f"states is a {type(states).__name__}; give a State (scene.init) or ensemble.stack_states(...).")
    if not is_params(params):
        raise ValueError(
            f"params is a {type(params).__name__}; give the scene's law's parameters, e.g. "
            "jaxrot.ContactParams(k_n=...)."
        )
    sizes = {}
    if states.x.ndim == 3:
        sizes["states"] = states.x.shape[0]
    elif states.x.ndim != 2:
        raise ValueError(f"states.x has shape {states.x.shape}; give (N, 3) for one state or (B, N, 3) for B members.")
    for name in param_names(params):
        shape = jnp.shape(getattr(params, name))
        if len(shape) in ((1, 3) if tables else (1,)):
            sizes[f"params.{name}"] = shape[0]
        elif shape and not (tables and len(shape) == 2):
            raise ValueError(
                f"params.{name} has shape {shape}; give a scalar (shared by all members) or a (B,) array"
                + (", or an (S, S) table (shared) or (B, S, S) tables." if tables else ".")
            )
    if not sizes:
        raise ValueError(
            "neither states nor params have a batch axis; stack member states with "
            "ensemble.stack_states(scene, [...]) or give params leaves of shape (B,)."
        )
    if len(set(sizes.values())) > 1:
        listing = ", ".join(f"{k}: {v}" for k, v in sizes.items())
        raise ValueError(
            f"batch axes of mismatched sizes ({listing}); every batched input needs the same number of "
            "members B along its leading axis (give shared values as scalars / one unbatched State)."
        )
    return next(iter(sizes.values()))


def _broadcast(states, params, scene=None):
    """(states, params) with every leaf batched to B members; params in the states' dtype."""
    tables = scene is not None and scene.species is not None
    b = _batch_size(states, params, tables)
    if states.x.ndim == 2:
        states = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (b,) + jnp.shape(a)), states)
    dtype = states.x.dtype

    def batch(p):
        p = jnp.asarray(p, dtype)
        shared = p.ndim == 0 or (p.ndim == 2 and tables)
        return jnp.broadcast_to(p, (b,) + p.shape) if shared else p

    return states, jax.tree_util.tree_map(batch, params), b


# ---- the batched step and scan ------------------------------------------------


def _batched_step(scene, states, params):
    """One step of every member (vmapped); each member's neighbour list is rebuilt when it needs it
    (`jaxrot.neighbors.update` keeps the decision per member under vmap).

    Like `jaxrot.rollout`'s step, a member whose step raises a fatal flag keeps
    its old state and records the flag: `make_step`'s guarded step, vmapped.
    """
    return jax.vmap(lambda state, p: _guarded_step(scene, state, p))(states, params)


def _scan_vmapped(scene, states, params, n_frames, every, record):
    """n_frames blocks of `every` steps of all members at once (vmapped); frames (B, F, ...) if `record`."""

    def inner(s, _):
        return _batched_step(scene, s, params), None

    def outer(s, _):
        s, _ = jax.lax.scan(inner, s, None, length=every)
        return s, (Trajectory.of(s) if record else None)

    states, frames = over_frames(outer, states, n_frames)
    if record:
        frames = jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), frames)  # member axis first
    return states, frames


def default_group_size(n_members):
    """How many members `rollout` and `run` step together by default: 1 on a CPU, all elsewhere.

    On a CPU one member's arrays stay in cache through its steps, and vmapping
    all members at once is slower (an earlier scratch probe, 64 members of 1,000
    spheres: groups of 1 939, of 64 586 member-steps/s); groups of 1 run about
    as fast as a Python loop of `jaxrot.run` (benchmarks/results/ensemble.md).
    A GPU needs the whole batch to fill it.
    """
    return 1 if jax.default_backend() == "cpu" else n_members


def _check_group_size(group_size, b):
    if group_size is None:
        return default_group_size(b)
    if isinstance(group_size, bool) or not isinstance(group_size, (int, np.integer)) or group_size < 1:
        raise ValueError(f"group_size = {group_size!r}; give a whole number of members >= 1, or None for the default.")
    if b % group_size:
        raise ValueError(
            f"group_size = {group_size} does not divide the {b} members; use a divisor of {b} "
            f"(e.g. {max(d for d in range(1, group_size + 1) if b % d == 0)}) or None for the default."
        )
    return int(group_size)


def _scan(scene, states, params, n_frames, every, record, group_size):
    """The members' steps, in groups of `group_size`: a `lax.map` over groups, each group vmapped.

    The members are independent, so each group runs all its steps before the
    next group starts; the result does not depend on the grouping.
    """
    b = states.x.shape[0]
    if group_size == b:
        return _scan_vmapped(scene, states, params, n_frames, every, record)
    grouped = jax.tree_util.tree_map(lambda a: a.reshape((b // group_size, group_size) + a.shape[1:]), (states, params))
    states, frames = jax.lax.map(
        lambda group: _scan_vmapped(scene, group[0], group[1], n_frames, every, record), grouped
    )
    return jax.tree_util.tree_map(lambda a: a.reshape((b,) + a.shape[2:]), (states, frames))


def rollout(scene, states: State, params, n_steps: int, record_every=None, group_size=None):
    """`n_steps` steps of every member as `lax.scan`s: pure, jit-able, differentiable.

    Args:
      states: a batched State (B members, `stack_states`) or one State shared by all.
      params with (B,) leaves, scalars, or a mix.
      record_every: if given, also return a `Trajectory` with leaves (B, F, ...),
        every `record_every`-th state of each member.
      group_size: members stepped together (vmapped); groups run one after
        another (`lax.map`). A divisor of B; None: `default_group_size(B)`
        (1 on a CPU, B elsewhere). Results do not depend on it.
    Returns:
      The batched final state (and the Trajectory). As in `jaxrot.rollout`, a
      member that raises a flag stops changing and `state.error[i]` says why.

    One gradient per member in one call: the members are independent, so with
    batched params, `jax.grad(lambda p: jnp.sum(loss(rollout(scene, s, p, n))))(params)`
    has leaves (B,), member i's gradient in entry i.
    """
    n_steps = _check_count(n_steps, "n_steps")
    states, params, b = _broadcast(states, params, scene)
    group_size = _check_group_size(group_size, b)
    record = record_every is not None
    every = _check_every(n_steps, record_every) if record else n_steps
    if every == 0:
        return states
    states, frames = _scan(scene, states, params, n_steps // every, every, record, group_size)
    return (states, frames) if record else states


# ---- the host driver ----------------------------------------------------------


def _to_host(tree):
    """Numpy copies of (possibly sharded, possibly multi-host) arrays."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree_util.tree_map(np.asarray, tree)


def _batch_mesh(states):
    """The mesh whose "batch" axis the members are split over (`shard`), or None."""
    sharding = states.x.sharding
    if isinstance(sharding, NamedSharding) and sharding.spec and sharding.spec[0] == "batch":
        if sharding.mesh.size > 1:
            return sharding.mesh
    return None


def _compiled_scan(scene, n_frames, every, group_size, mesh=None):
    """The jitted scan of `run`; with a mesh, each device runs its own members (`shard_map`):
    the members are independent, so the devices never wait for each other within a chunk."""
    def make():
        scan = cache.bind(_scan, scene, n_frames=n_frames, every=every, record=True, group_size=group_size)
        if mesh is not None:
            batch = PartitionSpec("batch")
            # check_vma=False: loop carries start as constants shared by the devices and
            # become per-device values; every member is local, so nothing is mixed across devices
            scan = jax.shard_map(
                scan, mesh=mesh, in_specs=(batch, batch), out_specs=(batch, batch), check_vma=False
            )
        return jax.jit(scan)

    return cache.per_scene(scene, ("ensemble_scan", n_frames, every, group_size, mesh), make)


def _check_members(scene, states, params):
    b = states.x.shape[0]
    if states.x.shape[1:] != (scene.n, 3):
        raise ValueError(
            f"states have x of shape {states.x.shape}; this scene of {scene.n} spheres needs (B, {scene.n}, 3)."
        )
    bad = np.flatnonzero(_to_host(states.error) & errors.FATAL)
    if bad.size:
        raise ValueError(
            f"member {bad[0]} carries error flags ({errors.describe(int(_to_host(states.error)[bad[0]]))}); "
            "continue from a good state (an EnsembleError's .state)."
        )
    host_params = _to_host(params)
    for i in range(b):
        try:
            scene.check_params(member(host_params, i))
        except ValueError as e:
            raise ValueError(f"member {i}: {e}") from None


def _grow(states, scene, extra_capacity, cells=True):
    """Every member's neighbour list reallocated with `extra_capacity` more slots per sphere (and
    per cell unless `cells` is False), history remapped."""
    nb = states.neighbors
    k = nb.max_occupancy + extra_capacity
    c = nb.cell_list_capacity if nb.cell_list_capacity is None or not cells else nb.cell_list_capacity + extra_capacity
    active = None if states.pool is None else _to_host(states.pool.active)
    neighbors = _lists_at(scene, _to_host(states.x), k, c, active, _to_host(states.step))
    sharding = states.x.sharding
    if isinstance(sharding, NamedSharding):  # keep the members on their devices
        neighbors = jax.device_put(neighbors, NamedSharding(sharding.mesh, PartitionSpec(sharding.spec[0])))
    return _with_neighbors(scene, states, neighbors)


def run(
    scene, states: State, params, n_steps: int, record_every=None, chunk_steps: int = 1000,
    group_size=None,
):
    """Advance every member by `n_steps`, safely; the ensemble version of `jaxrot.run`.

    The steps run as jitted chunks of about `chunk_steps`. After each chunk the
    members' error flags are read: if any member's neighbour list overflowed,
    the capacity grows for all members (it is one static shape) and the chunk
    is recomputed from its start, so nothing is lost; any other flag raises an
    `EnsembleError` (a `jaxrot.SimulationError`) naming the member, whose
    `.state` is the last good batched state.

    Args:
      states, params: as for `rollout`; sharded inputs (`shard`) stay sharded.
      record_every: if given, also return a `Trajectory` (numpy leaves of
        shape (B, F, ...)) of every `record_every`-th state.
      group_size: as for `rollout`, per device when sharded (a divisor of
        the members each device holds).
    Returns:
      The batched final state, or (state, trajectory) with `record_every`.
    """
    states, params, _ = _broadcast(states, params, scene)
    _check_members(scene, states, params)
    n_steps = _check_count(n_steps, "n_steps")
    chunk_steps = _check_count(chunk_steps, "chunk_steps")
    if chunk_steps == 0:
        raise ValueError("chunk_steps must be > 0.")
    mesh = _batch_mesh(states)
    local = states.x.shape[0] // (mesh.size if mesh is not None else 1)  # members per device
    group_size = _check_group_size(default_group_size(local) if group_size is None else group_size, local)
    every = _check_every(n_steps, record_every) if record_every is not None else None

    frames, done, extra = [], 0, 0
    warned = int(np.bitwise_or.reduce(_to_host(states.error)))
    while done < n_steps:
        n_frames, step_len = _chunk(n_steps, done, chunk_steps, every)
        new_states, chunk_frames = _compiled_scan(scene, n_frames, step_len, group_size, mesh)(states, params)
        member_errors = _to_host(new_states.error)
        fatal = member_errors & errors.FATAL
        if np.any(fatal & errors.NEIGHBOR_OVERFLOW):
            extra = _more_head_room(extra, states.neighbors.idx.shape[-1])
            states = _grow(states, scene, extra, cells=nlist.cells_overflowed(new_states.neighbors))
            continue
        if np.any(fatal):
            trajectory = _concatenate_frames(frames) if frames else None
            raise EnsembleError(fatal, _to_host(new_states.step), states, trajectory, scene.dt)
        new_bits = np.bitwise_or.reduce(member_errors) & ~warned
        if new_bits:
            warned |= int(new_bits)
            warn_flags(new_bits, new_states, scene.dt)
        states = new_states
        done += n_frames * step_len
        if every is not None:
            frames.append(_to_host(chunk_frames))
    if every is None:
        return states
    if not frames:
        return states, jax.tree_util.tree_map(lambda a: np.asarray(a)[:, None][:, :0], _to_host(Trajectory.of(states)))
    return states, _concatenate_frames(frames)


def _concatenate_frames(parts):
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=1), *parts)


# ---- devices ------------------------------------------------------------------


def shard(states: State, params, devices=None):
    """(states, params) with the member axis split over `devices` (default: all, on every host).

    The devices form a 1-D `Mesh` with axis "batch"; every leaf is placed with
    `NamedSharding(mesh, PartitionSpec("batch"))`, i.e. member i lives on one
    device with all its spheres. Unbatched inputs are broadcast to B members
    first. `rollout` and `run` then compute each member where it lives; `run`
    maps its chunks over the devices (`jax.shard_map`), so no data crosses
    between devices within a chunk.

    With several hosts, call `jax.distributed.initialize()` first and build the
    same full batch on every host: each host places only its own devices' members.
    """
    states, params, b = _broadcast(states, params)
    devices = jax.devices() if devices is None else list(devices)
    if b % len(devices):
        raise ValueError(
            f"a batch of {b} members does not divide over {len(devices)} devices; use a multiple of "
            f"{len(devices)} members (e.g. pad to {-(-b // len(devices)) * len(devices)} with copies) "
            "or pass devices=... with a number of devices that divides it."
        )
    sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))

    def place(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])

    return jax.tree_util.tree_map(place, states), jax.tree_util.tree_map(place, params)
