"""The initial `State` of a scene: validated inputs, a neighbour list, the law's history and the t = 0 forces."""

import jax
import jax.numpy as jnp

from jaxrot import cache, pool, walls
from jaxrot import neighbors as nlist
from jaxrot.forces import total_forces
from jaxrot.state import State


def initial_history(scene, pair_shape, dtype):
    """The law's per-contact state at the start: (pair history (N, K, ...), wall history (N, W, ...))."""
    n = pair_shape[0]
    return scene.law.init_history(tuple(pair_shape), dtype), scene.law.init_history((n, scene.wall_columns), dtype)


def init(scene, x, v=None, omega=None, q=None, params=None, active=None) -> State:
    """`Scene.init`: the state at t = 0, with the forces of `params` (gravity alone without)."""
    x, v, omega, q = scene.validated_start(x, v, omega, q, active)
    dtype = x.dtype
    start = pool.initial(scene, active, dtype)
    if start is None:
        neighbors = nlist.allocate(scene, x)
    else:  # the grid spans the active spheres and the insertion sites (in free space)
        like = jnp.asarray(pool.span(scene, x, start.active), dtype)
        neighbors = nlist.allocate(scene, x, like=like, active=start.active)
        v, omega = (jnp.where(start.active[:, None], a, 0.0) for a in (v, omega))  # the waiting ones are still
    history = initial_history(scene, neighbors.idx.shape, dtype)
    # float32 positions get a low part (State.x_lo): a step's drift far from the origin
    # falls below float32's spacing there
    x_lo = jnp.zeros_like(x) if dtype == jnp.float32 else None
    state = State(
        x=x, v=v, q=q, omega=omega,
        force=jnp.zeros_like(x), torque=jnp.zeros_like(x),
        neighbors=neighbors, history=history,
        step=jnp.zeros((), jnp.int32), error=jnp.zeros((), jnp.int32), x_lo=x_lo,
        walls=walls.initial_args(scene.walls, dtype), pool=start,
    )
    if params is not None:
        scene.check_params(params)
        params = params.astype(dtype)
    forces = cache.per_scene(scene, "init_forces", lambda: jax.jit(cache.bind(total_forces, scene, dt=0.0)))
    # dt = 0: at t = 0 no time has passed, so the law's history (a shear displacement) does not advance
    force, torque, history, _ = forces(x, v, omega, neighbors, history, params, x_lo, wall_args=state.walls,
                                       active=pool.active_of(state), step=state.step)
    return state.replace(force=force, torque=torque, history=history)


def with_forces(scene, state: State, params) -> State:
    """`state` with force and torque re-evaluated for `params` (traceable, differentiable in both).

    `scene.init(params=...)` evaluates the t = 0 forces for the parameters it
    was given, and the first half-kick of a run uses them; a run at other
    parameters (a fit, a finite difference, a gradient by params) starts by
    recomputing them, as `scene.init` would have, for its own values.
    """
    params = params.astype(state.x.dtype)
    force, torque, history, _ = total_forces(
        scene, state.x, state.v, state.omega, state.neighbors, state.history, params, state.x_lo, dt=0.0,
        t=state.step.astype(state.x.dtype) * scene.dt, wall_args=state.walls, active=pool.active_of(state),
        step=state.step,
    )
    return state.replace(force=force, torque=torque, history=history)
