"""The pure step keeps its promises: from Scene.init, a lax.scan of step, rollout, vmap and grad lose no contact.

Scene.init allocates the neighbour capacity that no configuration within the
overlap guard can exceed (jaxrot.neighbors.capacity_bound), so scenes whose
neighbour counts grow far beyond their start (a gas that clusters, a pour that
densifies, a crystal that melts, members that drift apart) run in a plain
scan exactly as `run` runs them and as a list with room for every sphere does.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import errors, neighbors

K_N, GAMMA_N, GAMMA_T, MU = 1e4, 20.0, 2.0, 0.3
PARAMS = jaxrot.ContactParams(k_n=K_N, gamma_n=GAMMA_N, gamma_t=GAMMA_T, mu=MU)
DT = float(jaxrot.contact_duration(PARAMS, 1.0, 1.0)) / 50


def _cluster(n_side=4, seed=1):
    """A loose cube of spheres all heading for its centre: a gas that clusters."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = 2.2 * g + rng.uniform(-0.05, 0.05, g.shape)
    return x, -0.8 * (x - x.mean(0))


def _pour(n_side=4, seed=2):
    """Spheres on a loose lattice falling into a closed box under gravity: a pour that densifies."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = 1.5 * g + 0.75 + rng.uniform(-0.1, 0.1, g.shape)
    return x, rng.normal(0, 0.3, x.shape)


def _melt(seed=3):
    """A compressed simple-cubic crystal with fast thermal motion: a crystal that melts (periodic)."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return 1.02 * (g + 0.5), rng.normal(0, 2.0, g.shape)


CASES = {
    "gas that clusters": (_cluster, dict(), 2000),
    "pour that densifies": (_pour, dict(walls=jaxrot.box_walls((0, 0, 0), (6.0, 6.0, 8.0)), gravity=(0, 0, -9.81)), 2500),
    "crystal that melts": (_melt, dict(box=(4.08, 4.08, 4.08)), 1500),
}


def _scan(scene, state, n):
    step = jaxrot.make_step(scene)
    return jax.lax.scan(lambda s, _: (step(s, PARAMS), None), state, None, length=n)[0]


def _ample(scene, state):
    """The same state with a list that has a slot for every other sphere."""
    return state.replace(neighbors=neighbors.allocate(scene, state.x, capacity=scene.n - 1))


def _occupancy(state):
    return int(np.max(np.sum(np.asarray(state.neighbors.idx) < state.x.shape[0], axis=1)))


@pytest.mark.parametrize("case", list(CASES))
def test_a_plain_scan_from_init_loses_no_contact(case):
    make, options, n_steps = CASES[case]
    x, v = make()
    n = len(x)
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), dt=DT, **options)
    start = scene.init(x, v, params=PARAMS)
    measured = _occupancy(start)
    scanned = jax.jit(lambda s: _scan(scene, s, n_steps))
    end = scanned(start)
    # no flag: nothing overflowed, and every overlap stayed within the guard the capacity is sized for
    assert int(end.error) == 0, errors.describe(int(end.error))
    # the neighbour count grew well past what a list measured at the start (x 1.25) held
    assert _occupancy(end) > 1.25 * measured, (measured, _occupancy(end))
    ample = scanned(_ample(scene, start))
    by_run = jaxrot.run(scene, start, PARAMS, n_steps)
    # the same trajectory as a list with room for every sphere and as run: to roundoff (the programs
    # differ), grown by the chaos of thousands of collisions (measured up to 3.5e-12 in the melting crystal)
    for other in (ample, by_run):
        np.testing.assert_allclose(np.asarray(end.x), np.asarray(other.x), rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(end.omega), np.asarray(other.omega), rtol=0, atol=1e-9)
    assert end.neighbors.idx.shape[1] == start.neighbors.idx.shape[1]  # run never needed to grow it


def _gas_members(pair_kernel="auto"):
    """A periodic gas of 64 spheres and three members that drift apart: other velocities, other mu."""
    rng = np.random.default_rng(4)
    g = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = 1.4 * (g + 0.5) + rng.uniform(-0.15, 0.15, g.shape)
    scene = jaxrot.Scene(np.full(64, 0.5), np.ones(64), box=(5.6, 5.6, 5.6), dt=DT, pair_kernel=pair_kernel)
    states = [scene.init(x, s * rng.normal(0, 1.0, x.shape), params=PARAMS) for s in (0.5, 1.0, 2.0)]
    return scene, jax.tree_util.tree_map(lambda *a: jnp.stack(a), *states), jnp.array([0.1, 0.3, 0.5]), states


# the default (on a CPU the compiled kernel: its list update in place, one call for all members) and the
# pure-JAX path (its per-member rebuild rule, jaxrot.batching)
@pytest.mark.parametrize("pair_kernel", ["auto", "jax"])
def test_a_plain_vmap_of_scans_gives_each_members_own_run_also_under_grad(monkeypatch, pair_kernel):
    from jaxrot import forces

    monkeypatch.setattr(forces, "PAIR_BLOCKS_FROM", 0)  # the skipped pair blocks of a large scene, here too
    scene, batch, mus, states = _gas_members(pair_kernel)
    assert batch.neighbors.cell_list_fn is not None  # a list on a cell grid: the kernel's update in place
    step = jaxrot.make_step(scene)

    def final(state, mu, n=300):
        params = jaxrot.ContactParams(k_n=K_N, gamma_n=GAMMA_N, gamma_t=GAMMA_T, mu=mu)
        return jax.lax.scan(lambda s, _: (step(s, params), None), state, None, length=n)[0]

    def kinetic(state, mu):
        end = final(state, mu)
        return 0.5 * jnp.sum(end.v**2), end

    # the batch's final states and the gradient of a loss summed over it (a calibration's), in one program
    (_, batched), summed = jax.jit(jax.value_and_grad(
        lambda m: (lambda k, end: (jnp.sum(k), end))(*jax.vmap(kinetic)(batch, m)), has_aux=True))(mus)
    one = jax.jit(jax.value_and_grad(kinetic, argnums=1, has_aux=True))  # each member alone, and its gradient
    each = []
    for i, (state, mu) in enumerate(zip(states, mus)):
        (_, alone), g = one(state, mu)
        each.append(float(g))
        assert int(alone.error) == 0
        np.testing.assert_array_equal(np.asarray(batched.x[i]), np.asarray(alone.x))  # bit for bit
        np.testing.assert_array_equal(np.asarray(batched.neighbors.idx[i]), np.asarray(alone.neighbors.idx))
        # the list was last rebuilt where the member alone rebuilt it: its own decisions, not the batch's
        np.testing.assert_array_equal(
            np.asarray(batched.neighbors.reference_position[i]), np.asarray(alone.neighbors.reference_position)
        )
    assert all(np.isfinite(each)) and max(abs(g) for g in each) > 0
    # the summed loss's gradient is each member's own
    np.testing.assert_allclose(np.asarray(summed), each, rtol=1e-12)


def test_step_refuses_a_dt_above_a_tenth_of_the_contact_duration_like_init_and_run():
    scene = jaxrot.Scene(np.full(2, 0.5), np.ones(2), dt=DT)
    state = scene.init(np.array([[0.0, 0, 0], [1.2, 0, 0]]), params=PARAMS)
    stiff = jaxrot.ContactParams(k_n=K_N * 400, gamma_n=GAMMA_N)  # t_c 20x shorter: dt = t_c / 2.5
    step = jaxrot.make_step(scene)
    with pytest.raises(ValueError) as by_init:
        scene.init(np.asarray(state.x), params=stiff)
    with pytest.raises(ValueError) as by_run:
        jaxrot.run(scene, state, stiff, 10)
    with pytest.raises(ValueError) as by_step:
        step(state, stiff)
    with pytest.raises(ValueError) as in_scan:  # concrete parameters closed over by a scan are checked too
        jax.lax.scan(lambda s, _: (step(s, stiff), None), state, None, length=3)
    assert "exceeds 0.1 of the shortest contact duration" in str(by_step.value)
    assert str(by_init.value) == str(by_run.value) == str(by_step.value) == str(in_scan.value)
    # parameters traced by the user's own jit are checked where they came in, not here
    assert int(jax.jit(step)(state, stiff).step) == 1


def test_skipped_pair_blocks_change_nothing(monkeypatch):
    # rows with 0 to ~30 neighbours in 79 slots: blocks of 4 to slot 16, then 16-32, 32-64 and 64-79 (skipped)
    from jaxrot import contacts, forces

    monkeypatch.setattr(forces, "PAIR_BLOCKS_FROM", 0)
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.uniform(0, 2.0, (40, 3)), rng.uniform(4.0, 12.0, (40, 3))])  # a clump and a gas
    n = len(x)
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), dt=DT)
    state = scene.init(x, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), params=PARAMS)
    nb = neighbors.allocate(scene, state.x, capacity=n - 1)
    used = np.sum(np.asarray(nb.idx) < n, axis=1)
    assert 16 < used.max() < 32 and used.min() == 0, used.max()
    d = contacts.displacements(state.x, state.x_lo, nb.reference_position, scene.box)
    sums = jax.jit(lambda blocks, *a: forces.pair_sums(scene, *a, PARAMS, blocks=blocks)[:3], static_argnums=0)
    args = (d, state.v, state.omega, nb.idx, nb.offset)
    blocked, whole = sums(True, *args), sums(False, *args)
    assert float(jnp.max(jnp.abs(whole[0]))) > 1.0  # the clump pushes hard
    for a, b in zip(blocked, whole):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14, atol=1e-12)


def test_grad_with_respect_to_a_whole_state():
    # the list's float leaves (offsets, reference positions) carry no derivative into the rebuild's
    # per-member rule, which has no reverse mode: grad w.r.t. a State works, and its x part is the
    # gradient w.r.t. the positions alone
    scene = jaxrot.Scene([0.5, 0.5], [1.0, 1.0], dt=DT)
    state = scene.init([[0.0, 0, 0], [1.05, 0.1, 0]], [[1.0, 0, 0], [-1.0, 0, 0]], params=PARAMS)
    step = jaxrot.make_step(scene)

    def loss(s):
        return jnp.sum(jax.lax.scan(lambda c, _: (step(c, PARAMS), None), s, None, length=200)[0].v ** 2)

    whole = jax.grad(loss, allow_int=True)(state)
    by_x = jax.grad(lambda x: loss(state.replace(x=x)))(state.x)
    assert float(jnp.max(jnp.abs(by_x))) > 0.05  # the collision makes the loss depend on where it starts (0.19)
    np.testing.assert_allclose(np.asarray(whole.x), np.asarray(by_x), rtol=1e-12, atol=1e-12)


def test_the_batched_rebuild_off_the_cpu_gives_each_members_own_run(monkeypatch):
    # off the CPU, under vmap the batch rebuilds when a member needs it and keeps the others' lists:
    # run here by making the rule believe it is not on a CPU
    from jaxrot import batching

    monkeypatch.setattr(batching, "sequential_on_cpu", lambda: False)
    rng = np.random.default_rng(6)
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = 1.4 * (g + 0.5) + rng.uniform(-0.15, 0.15, g.shape)
    scene = jaxrot.Scene(np.full(27, 0.5), np.ones(27), box=(4.2, 4.2, 4.2), dt=DT)
    states = [scene.init(x, s * rng.normal(0, 1.0, x.shape), params=PARAMS) for s in (0.3, 2.0)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *states)
    step = jaxrot.make_step(scene)
    final = jax.jit(lambda s: jax.lax.scan(lambda c, _: (step(c, PARAMS), None), s, None, length=200)[0])
    batched = jax.jit(jax.vmap(final))(batch)
    for i, state in enumerate(states):
        alone = final(state)
        assert int(alone.error) == 0
        np.testing.assert_array_equal(np.asarray(batched.x[i]), np.asarray(alone.x))
        # the list was last rebuilt where the member alone rebuilt it (a batch that rebuilt every
        # member whenever one needed it would have moved the slow member's reference positions)
        np.testing.assert_array_equal(np.asarray(batched.neighbors.reference_position[i]),
                                      np.asarray(alone.neighbors.reference_position))
