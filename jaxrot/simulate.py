"""The step and the drivers built on it.

- `make_step(scene)`: a pure `step(state, params) -> state`, jitted and cached
  per scene; it works under `jit`, `lax.scan`, `vmap` and `grad`.
- `rollout(scene, state, params, n_steps)`: a fixed-length `lax.scan` of that
  step, differentiable, that never leaves the traced world (error flags stay in
  `state.error`).
- `run(scene, state, params, n_steps)`: the driver for long runs. It scans in
  chunks, reads the error flags between chunks, grows the neighbour list and
  recomputes a chunk after an overflow, and turns other flags into a
  `SimulationError` that carries the last good state.
"""

import dataclasses
import functools
import warnings
import weakref

import jax
import jax.numpy as jnp
import numpy as np

from jaxrot import batching, cache, errors, lees_edwards, pool, walls
from jaxrot import neighbors as nlist
from jaxrot.errors import SimulationError
from jaxrot.forces import total_forces
from jaxrot.integrate import drift, half_kick
from jaxrot.state import State


def _remap_history(scene, history, old_idx, new_idx, changed=None):
    """Histories are (pair_history, wall_history); only pair slots move (as the law carries them).

    The remap (O(N K^2)) runs only on steps whose list changed (`changed`, a bool scalar: the list
    was rebuilt; None: the slots differ): it maps an unchanged list's history onto itself, so under
    `vmap` it may run for all members when any member's list changed (`batching.any_member`).
    """
    pair_history, wall_history = history
    if not jax.tree_util.tree_leaves(pair_history):
        return history
    if old_idx.shape != new_idx.shape:  # a list reallocated to another capacity (on the host)
        return scene.law.remap_history(pair_history, old_idx, new_idx), wall_history
    changed = batching.any_member(jnp.any(old_idx != new_idx) if changed is None else changed)
    remap = lambda h: scene.law.remap_history(h, old_idx, new_idx)  # noqa: E731
    return jax.lax.cond(changed, remap, lambda h: h, pair_history), wall_history


def _rebuilt(old, new):
    """Whether list `new` is `old` rebuilt since (a bool scalar), or None where a list keeps no count."""
    if old.rebuilds is None or new.rebuilds is None:
        return None
    return old.rebuilds != new.rebuilds


def kick_drift(scene, state: State) -> State:
    """First half of a step: half kick of (v, omega), then drift of (x, q).

    Returns `state` with the half-step velocities and the new positions and
    orientations; force, torque and neighbours are still those of the old x.
    """
    dt = scene.dt
    dtype = state.x.dtype
    v, omega = half_kick(
        state.v, state.omega, state.force, state.torque,
        jnp.asarray(scene.mass, dtype), jnp.asarray(scene.inertia, dtype), dt,
    )
    if not scene.law.friction:  # without friction no torque ever acts
        omega = state.omega
    le = scene.lees_edwards
    box = scene.box if le is None else None  # Lees-Edwards boundaries wrap with the images' slide
    if state.x_lo is None:
        x, q = drift(state.x, state.q, v, omega, dt, box, scene.orientation)
        x_lo = None
    else:
        x, q, x_lo = drift(state.x, state.q, v, omega, dt, box, scene.orientation, state.x_lo)
    if le is not None:
        x, x_lo, v = lees_edwards.wrap(x, v, scene.box, le.at(scene.box, dt, state.step + 1, dtype),
                                       le.velocity(scene.box, dt, dtype), x_lo)
    return state.replace(x=x, q=q, v=v, omega=omega, x_lo=x_lo)


def finish_step(scene, old: State, half: State, neighbors, params) -> State:
    """Second half of a step: forces at the new x, then the closing half kick.

    Args:
      old: the state the step started from (its force and torque feed the
        "predicted" damping velocity).
      half: the result of `kick_drift(scene, old)`.
      neighbors: the neighbour list updated for `half.x`.
    """
    dt = scene.dt
    dtype = half.x.dtype
    params = params.astype(dtype)
    mass = jnp.asarray(scene.mass, dtype)
    inertia = jnp.asarray(scene.inertia, dtype)
    x, v, omega = half.x, half.v, half.omega
    history = _remap_history(scene, old.history, old.neighbors.idx, neighbors.idx, _rebuilt(old.neighbors, neighbors))
    step = old.step + 1
    # a mesh's columns follow the spheres, and so does their history (nothing to do without meshes)
    history = history[0], walls.remap_history(scene.walls, history[1], old.x, x, old.step.astype(dtype) * dt,
                                              step.astype(dtype) * dt, old.walls)

    # The dashpot and the friction see the half-step velocities (as LAMMPS'
    # velocity Verlet does), or an explicit estimate of the full-step ones.
    v_seen, omega_seen = v, omega
    if scene.damping_velocity == "predicted":
        v_seen, omega_seen = half_kick(v, omega, old.force, old.torque, mass, inertia, dt)
    force, torque, history, overlap_flags = total_forces(
        scene, x, v_seen, omega_seen, neighbors, history, params, half.x_lo,
        t=step.astype(dtype) * dt, wall_args=old.walls, active=pool.active_of(old), step=step,
    )

    v, new_omega = half_kick(v, omega, force, torque, mass, inertia, dt)
    if scene.law.friction:
        omega = new_omega
    finite = jnp.isfinite(x).all() & jnp.isfinite(v).all() & jnp.isfinite(omega).all()
    error = (
        old.error
        | overlap_flags
        | errors.flag(neighbors.did_buffer_overflow, errors.NEIGHBOR_OVERFLOW)
        | errors.flag(~finite, errors.NON_FINITE)
    )
    new = State(
        x=x, v=v, q=half.q, omega=omega, force=force, torque=torque,
        neighbors=neighbors, history=history, step=step, error=error, x_lo=half.x_lo, walls=old.walls,
        pool=old.pool,
    )
    # spheres leave through the outlets and enter from the inserters (the next step's list sees them)
    new, pool_flags = pool.exchange(scene, new)
    return new.replace(error=new.error | pool_flags)


def _step(scene, state: State, params) -> State:
    half = kick_drift(scene, state)
    return finish_step(scene, state, half, nlist.update(scene, state.neighbors, half.x, pool.active_of(state),
                                                        state.step + 1), params)


def _guarded_step(scene, state: State, params) -> State:
    return keep_if_flagged(scene, _step(scene, state, params), state)


class _ParamsChecked:
    """`scene.check_params` for concrete parameters, once per parameter set (by identity or value);
    traced parameters (inside jit, scan, vmap, grad) are checked where they came in."""

    def __init__(self, scene):
        self.scene, self.seen = weakref.ref(scene), {}  # weakly: this lives in the scene's cache

    def __call__(self, params):
        leaves = jax.tree_util.tree_leaves(params)
        if any(isinstance(a, jax.core.Tracer) for a in leaves):
            return
        key = (type(params),) + tuple(
            ("value", type(a), a) if isinstance(a, (int, float, np.generic)) else ("id", id(a)) for a in leaves
        )
        if key in self.seen:
            return
        self.scene().check_params(params)
        if len(self.seen) > 32:
            self.seen.pop(next(iter(self.seen)))
        self.seen[key] = params  # held, so that an id is not reused while it is a key


def make_step(scene):
    """The pure step of `scene`: `step(state, params) -> state`, jitted, cached per scene.

    Called with concrete parameters (not traced), it first checks them as
    `Scene.init` and `run` do: it refuses dt above a tenth of the shortest
    contact duration and warns where the friction would chatter (once per
    parameter set), also when a scan or a loop closes over them. Parameters
    traced by the caller's own `jit`, `vmap` or `grad` are not checked here:
    check them where they enter (`scene.check_params(params)`), as `run`,
    `rollout`, `ensemble` and `calibrate` do.
    A step that raises a fatal flag (`jaxrot.errors.FATAL`: a neighbour
    overflow, a non-finite value, an unresolved contact) returns the state it
    was given with the flag in `state.error`, so a scan stops changing there;
    `jaxrot.errors.check(state)` turns it into an exception.
    """
    return cache.per_scene(scene, "step", lambda: _make_step(scene))


def _make_step(scene):
    jitted = jax.jit(cache.bind(_guarded_step, scene))
    checked = _ParamsChecked(scene)

    @functools.wraps(jitted)
    def step(state, params):
        checked(params)
        return jitted(state, params)

    step.jitted = jitted
    for name in ("lower", "trace", "eval_shape", "_cache_size", "clear_cache"):  # as jax.jit's functions have
        setattr(step, name, getattr(jitted, name))
    return step


def keep_if_flagged(scene, new: State, old: State) -> State:
    """`new`, or `old` with new's error flags if a fatal flag is set: a run stops changing at the
    first fatal flag (`jaxrot.errors.FATAL`); warnings only accumulate.

    Only the per-sphere leaves (and the law's history) are selected: the
    neighbour list of `new` is kept either way. It equals old's unless the
    step rebuilt it, and then it is complete for old's positions too (a list
    that overflowed was not taken, `jaxrot.neighbors.update`), so the frozen
    state is old's motion with a valid list, at a cost per step of what
    changes every step rather than of the (N, K) list.
    """
    good = ~errors.is_fatal(new.error)
    pick = lambda a, b: jnp.where(good, a, b)  # noqa: E731
    history = old.history
    if jax.tree_util.tree_leaves(history):
        # laid out for old's slots: move it to new's (the step's own remap, the same computation). A
        # lax.cond on the flag instead of the pick put copies in the selects' place: no faster
        history = _remap_history(scene, history, old.neighbors.idx, new.neighbors.idx,
                                 _rebuilt(old.neighbors, new.neighbors))
    return new.replace(
        x=pick(new.x, old.x), v=pick(new.v, old.v), q=pick(new.q, old.q), omega=pick(new.omega, old.omega),
        force=pick(new.force, old.force), torque=pick(new.torque, old.torque), step=pick(new.step, old.step),
        x_lo=None if new.x_lo is None else pick(new.x_lo, old.x_lo),
        history=jax.tree_util.tree_map(pick, new.history, history),
        pool=jax.tree_util.tree_map(pick, new.pool, old.pool),
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Frames of a run, leading axis the frame.

    x, v, omega, force, torque: (F, N, 3); q: (F, N, 4); step: (F,) the step
    count of each frame (time = step * dt); active: (F, N) bool, the spheres
    taking part in each frame (a scene with inserters or outlets), or None.
    """

    x: jax.Array
    v: jax.Array
    q: jax.Array
    omega: jax.Array
    force: jax.Array
    torque: jax.Array
    step: jax.Array
    active: jax.Array = None

    @staticmethod
    def of(state: State) -> "Trajectory":
        return Trajectory(
            x=state.x, v=state.v, q=state.q, omega=state.omega,
            force=state.force, torque=state.torque, step=state.step, active=pool.active_of(state),
        )

    @staticmethod
    def concatenate(parts):
        return jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=0), *parts)

    def __len__(self):
        return int(self.step.shape[0])


def _differentiable_step(scene, params, remat):
    """The guarded step for reverse mode, with the neighbour-list update kept out of the gradient.

    The list (integer slots, and the positions it was built at, which only
    enter comparisons) carries no derivative, so its update sees
    `stop_gradient(x)`; identical values, but reverse mode neither linearises
    the rebuild's `lax.cond` nor, with `remat`, recomputes it: only the
    physics of the step (`finish_step`) is rematerialised, from the stored
    state and the stored updated list. The freeze after a flag
    (`keep_if_flagged`) stays outside the rematerialised part: its flag is
    stored (a scalar per step), so reverse mode needs of the physics only what
    its VJP needs (with `pair_kernel="cpu"`, not the forward kernel again).
    """

    def physics(state, half, neighbors):
        return finish_step(scene, state, half, neighbors, params)

    if remat:
        physics = jax.checkpoint(physics)

    def step(state, _):
        half = kick_drift(scene, state)
        neighbors = nlist.update(scene, state.neighbors, half.x, pool.active_of(state), state.step + 1)
        return keep_if_flagged(scene, physics(state, half, neighbors), state), None

    return step


def _blocks(step, levels):
    """A function advancing a state by levels[0] steps, nested-checkpointed per `levels`.

    levels = (c_1, ..., c_k), each dividing the one before: the c_1 steps run
    as c_1 / c_2 blocks of c_2 steps, each block rematerialised (reverse mode
    stores its start state and recomputes it), and so on down to c_k; the
    last c_k steps store their intermediates. The empty tuple is one plain step.
    """
    if not levels:
        return lambda s: step(s, None)[0]
    inner = _blocks(step, levels[1:])
    length = levels[0] // (levels[1] if len(levels) > 1 else 1)
    block = jax.checkpoint(lambda s, _: (inner(s), None)) if len(levels) > 1 else (lambda s, _: (inner(s), None))
    return lambda s: jax.lax.scan(block, s, None, length=length)[0]


def _scan(scene, state, params, n_frames, every, record=True, checkpoint=None):
    """n_frames blocks of `every` guarded steps, with a frame after each block if `record`.

    checkpoint: None stores every step's intermediates for reverse mode;
    "step" rematerialises each step (stores one state per step); "block"
    rematerialises each block (stores one state per block, and one block's
    steps at a time while differentiating); a tuple (every, c_2, ..., c_k)
    nests blocks (see `rollout`), c_k = 1 ending in per-step rematerialisation.
    """
    levels = ()
    if isinstance(checkpoint, tuple):
        levels, checkpoint = tuple(checkpoint[1:]), "block"
    per_step = checkpoint == "step" or (levels and levels[-1] == 1)
    if levels and levels[-1] == 1:
        levels = levels[:-1]
    step = _differentiable_step(scene, params, remat=per_step)
    if checkpoint == "step":
        levels = ()
    advance = _blocks(step, (every,) + levels)

    def outer(s, _):
        s = advance(s)
        return s, (Trajectory.of(s) if record else None)

    if checkpoint == "block":
        outer = jax.checkpoint(outer)
    return over_frames(outer, state, n_frames)


def over_frames(outer, state, n_frames):
    """`lax.scan` of `outer(state, None) -> (state, frame)` over n_frames; frames stacked (F, ...).

    A single frame is one call, not a scan of length 1: nested in one, the
    steps' scan of a pure-JAX step ran 25-40% slower under XLA on the CPU
    (benchmarks/results/profile_step.md).
    """
    if n_frames == 1:
        state, frame = outer(state, None)
        return state, jax.tree_util.tree_map(lambda a: a[None], frame)
    return jax.lax.scan(outer, state, None, length=n_frames)


def rollout(scene, state: State, params, n_steps: int, record_every=None, checkpoint=None):
    """`n_steps` steps as one `lax.scan`: pure, jit-able and differentiable.

    Unlike `run`, it stays inside the traced world: no host checks between
    chunks, no reallocation of the neighbour list. Once a flag is raised
    (overflow, non-finite, excessive overlap) the state stops changing and
    `state.error` says why; check it with `jaxrot.errors.describe`. For
    gradients, allocate the neighbour list with enough head-room
    (`Scene(capacity_multiplier=...)` or `simulate.grow_neighbors`) so that it
    cannot overflow.

    Args:
      record_every: if given, also return a `Trajectory` of every
        `record_every`-th state (it must divide n_steps).
      checkpoint: memory of reverse-mode differentiation (results are the
        same; S = one state, ~0.25 MB for 1000 spheres in float64; see
        benchmarks/results/gradient_memory.md):
        None keeps every step's intermediates (memory ~ n_steps x ~30 S,
        and the slowest on CPU for long runs: the intermediates go to and
        from main memory);
        "step" recomputes each step from its stored state (memory
        ~ n_steps S; about 2 forward runs of work plus the backward pass);
        an int c stores one state every c steps and, while differentiating,
        the intermediates of one block of c steps (memory
        ~ (n_steps/c + 30 c) S);
        a tuple (c_1, c_2, ..., c_k), each dividing the one before, nests
        blocks: one state every c_1 steps, then within a block of c_1 one
        every c_2 steps, ...; a last c_k = 1 recomputes each step. (c, 1)
        with c ~ sqrt(n_steps) needs ~ 2 sqrt(n_steps) states for one more
        forward run of work than "step": the least memory for long rollouts.
        With `record_every`, c (or c_1) must equal it.
    Returns:
      The final state, and the `Trajectory` if `record_every` is given.
    """
    n_steps = _check_count(n_steps, "n_steps")
    record = record_every is not None
    every = _check_every(n_steps, record_every) if record else None
    mode = None
    if isinstance(checkpoint, str) and checkpoint == "step":
        mode = "step"
    elif isinstance(checkpoint, (tuple, list)):
        levels = _check_levels(checkpoint, n_steps, every)
        every, mode = levels[0], levels
    elif checkpoint is not None:
        block = _check_count(checkpoint, "checkpoint")
        if block == 0 or n_steps % block or (record and block != every):
            raise ValueError(
                f"checkpoint = {checkpoint!r}: give None, 'step', or a block length that divides "
                f"n_steps = {n_steps}" + (f" and equals record_every = {every}" if record else "")
                + "; or a tuple of nested block lengths such as (100, 1)."
            )
        every, mode = block, "block"
    if every is None:
        if n_steps == 0:
            return state
        every = n_steps
    # one compiled scan per (scene, length, recording, checkpointing), with the state and the parameters as its
    # arguments: called again (a notebook's loop, a test's chunks) it runs without tracing or compiling anew
    scan = cache.per_scene(scene, ("rollout_scan", n_steps // every, every, record, mode), lambda: jax.jit(
        cache.bind(_scan, scene, n_frames=n_steps // every, every=every, record=record, checkpoint=mode)))
    state, frames = scan(state, params)
    return (state, frames) if record else state


def _check_levels(checkpoint, n_steps, every):
    """Nested block lengths (c_1, ..., c_k): whole numbers >= 1, each dividing the one before."""
    levels = tuple(checkpoint)
    fix = "give e.g. (100, 1) for blocks of 100 steps, each step recomputed while differentiating"
    if not levels:
        raise ValueError(f"checkpoint = {checkpoint!r} is empty; {fix}.")
    for c in levels:
        if isinstance(c, (bool, np.bool_)) or not isinstance(c, (int, np.integer)) or c < 1:
            raise ValueError(f"checkpoint = {checkpoint!r}: every block length must be a whole number >= 1; {fix}.")
    levels = tuple(int(c) for c in levels)
    if n_steps % levels[0] or (every is not None and levels[0] != every):
        need = f"divide n_steps = {n_steps}" + (f" and equal record_every = {every}" if every is not None else "")
        raise ValueError(f"checkpoint = {checkpoint!r}: its first block length {levels[0]} must {need}.")
    for outer, inner in zip(levels, levels[1:]):
        if inner >= outer or outer % inner:
            raise ValueError(
                f"checkpoint = {checkpoint!r}: block length {inner} must be smaller than {outer} and divide it; {fix}."
            )
    return levels


def _check_count(n, name):
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"{name} = {n!r} must be a whole number >= 0.")
    return int(n)


def _check_every(n_steps, record_every):
    every = _check_count(record_every, "record_every")
    if every == 0 or n_steps % every:
        raise ValueError(f"record_every = {record_every} must be > 0 and divide n_steps = {n_steps}.")
    return every


def _compiled_scan(scene, n_frames, every):
    return cache.per_scene(scene, ("run_scan", n_frames, every), lambda: jax.jit(
        cache.bind(_scan, scene, n_frames=n_frames, every=every, record=True, checkpoint=None)
    ))


def _check_state(scene, state):
    if not isinstance(state, State):
        raise ValueError(f"state is a {type(state).__name__}; make one with scene.init(x, ...).")
    if state.x.shape != (scene.n, 3):
        raise ValueError(f"state has {state.x.shape[0]} spheres but the scene has {scene.n}; use scene.init.")
    pool.check_state(scene, state)
    if int(state.error) & errors.FATAL:
        raise ValueError(
            f"state carries error flags ({errors.describe(int(state.error) & errors.FATAL)}); "
            "continue from a good state (a SimulationError's .state)."
        )


def warn_flags(error, state, dt):
    """A RuntimeWarning for the warning bits of `error` (raised in the chunk that ends at `state`)."""
    bits = int(error) & errors.WARNINGS
    if bits:
        step = int(np.max(np.asarray(state.step)))
        warnings.warn(f"by step {step} (t = {step * dt:.6g}): {errors.describe(bits)}.", RuntimeWarning, stacklevel=3)


def grow_neighbors(scene, state: State, extra_capacity: int, cells=True) -> State:
    """`state` with `extra_capacity` more neighbour slots per sphere (and per cell unless `cells` is
    False), history remapped."""
    nb = state.neighbors
    extra = int(extra_capacity)
    cells = nb.cell_list_capacity if nb.cell_list_capacity is None or not cells else nb.cell_list_capacity + extra
    active = pool.active_of(state)
    like = None if active is None else jnp.asarray(pool.span(scene, state.x, active), state.x.dtype)
    new = nlist.allocate(scene, state.x, capacity=nb.max_occupancy + extra, cell_capacity=cells, like=like,
                         active=active, step=state.step)
    return state.replace(neighbors=new, history=_remap_history(scene, state.history, nb.idx, new.idx))


def _chunk(n_steps, done, chunk_steps, every):
    """(frames, steps per frame) of the next chunk of a driver: about chunk_steps steps, whole frames."""
    if every is None:
        return 1, min(chunk_steps, n_steps - done)
    return max(1, min(chunk_steps // every, (n_steps - done) // every)), every


def _more_head_room(extra, capacity):
    """Head-room after an overflow: at least half the current capacity (geometric growth
    across calls), doubling on repeated overflows (which also grows the cell list)."""
    return max(4, 2 * extra, capacity // 2)


def run(
    scene,
    state: State,
    params,
    n_steps: int,
    record_every=None,
    chunk_steps: int = 1000,
):
    """Advance `state` by `n_steps`, safely; the driver for long runs.

    The steps run as jitted `lax.scan` chunks of about `chunk_steps`. After
    each chunk the error flags are read: a neighbour-list overflow grows the
    list and recomputes the chunk from its start (nothing is lost, no contact
    is missed); any other flag raises `SimulationError`, whose `.state` is the
    last good state and `.trajectory` the frames recorded up to it.

    Args:
      record_every: if given, also return a `Trajectory` with the state after
        every `record_every` steps (it must divide n_steps).
    Returns:
      The final state, or (state, trajectory) with `record_every`.
    """
    _check_state(scene, state)
    scene.check_params(params)
    n_steps = _check_count(n_steps, "n_steps")
    chunk_steps = _check_count(chunk_steps, "chunk_steps")
    if chunk_steps == 0:
        raise ValueError("chunk_steps must be > 0.")
    every = _check_every(n_steps, record_every) if record_every is not None else None
    params = params.astype(state.x.dtype)

    frames = []
    done = 0
    extra = 0
    retries = 0
    warned = int(state.error) & errors.WARNINGS
    while done < n_steps:
        n_frames, step_len = _chunk(n_steps, done, chunk_steps, every)
        new_state, chunk_frames = _compiled_scan(scene, n_frames, step_len)(state, params)
        error = int(new_state.error)
        fatal = error & errors.FATAL
        if fatal == errors.NEIGHBOR_OVERFLOW:
            # recompute the chunk with more head-room
            retries += 1
            if retries > 30:
                raise SimulationError(error, state, Trajectory.concatenate(frames) if frames else None, scene.dt)
            extra = _more_head_room(extra, state.neighbors.idx.shape[1])
            state = grow_neighbors(scene, state, extra, cells=nlist.cells_overflowed(new_state.neighbors))
            continue
        if fatal:
            good = new_state.replace(error=jnp.int32(error & ~errors.FATAL))
            if every is not None:
                # frames after the flag repeat the frozen state: keep those taken on schedule
                scheduled = int(state.step) + every * np.arange(1, n_frames + 1)
                keep = np.asarray(chunk_frames.step) == scheduled
                frames.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[keep], chunk_frames))
            raise SimulationError(error, good, Trajectory.concatenate(frames) if frames else None, scene.dt)
        if error & ~warned:
            warned |= error
            warn_flags(error, new_state, scene.dt)
        state = new_state
        retries = 0
        done += n_frames * step_len
        if every is not None:
            frames.append(jax.tree_util.tree_map(np.asarray, chunk_frames))
    if every is None:
        return state
    if not frames:
        empty = Trajectory.of(state)
        return state, jax.tree_util.tree_map(lambda a: np.asarray(a)[None][:0], empty)
    return state, Trajectory.concatenate(frames)
