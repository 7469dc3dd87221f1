"""Contacts are never lost: far-apart spheres meet, the list grows when it overflows, periodic images."""


import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from helpers import damped_impact, head_on
from jaxrot.contacts import remap_pair_history


def test_spheres_that_start_far_apart_collide():
    k, gamma = 1e4, 20.0
    e_exact, t_c = damped_impact(k, gamma, 0.5, clamp=False)
    scene = jaxrot.Scene(np.full(2, 0.5), np.ones(2), dt=t_c / 50)
    params = jaxrot.ContactParams(k_n=k, gamma_n=gamma)
    # 20 diameters apart, far beyond cutoff + skin; many rebuilds happen on the way
    state = scene.init(np.array([[0.0, 0, 0], [20.0, 0.3, 0]]), v=np.array([[5.0, 0, 0], [-5.0, 0, 0]]), params=params)
    assert int(jnp.sum(state.neighbors.idx < 2)) == 0  # not neighbours at the start
    state = jaxrot.run(scene, state, params, 5000)  # they meet after about 4300 steps
    assert float(state.v[0, 0]) < 0 < float(state.v[1, 0])  # they bounced
    assert float(state.v[0, 1]) < 0  # the oblique offset deflected them sideways


def _cluster(n=64, seed=1):
    """A loose cube of spheres pulled into a tight clump: the neighbour count per sphere rises."""
    rng = np.random.default_rng(seed)
    side = round(n ** (1 / 3))
    g = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = 2.2 * g + rng.uniform(-0.05, 0.05, g.shape)
    v = -0.8 * (x - x.mean(0))  # everyone heads for the centre, reached at t = 1.25
    return x, v


def test_overflow_grows_the_list_and_recomputes_with_nothing_lost():
    x, v = _cluster()
    radius, mass = np.full(len(x), 0.5), np.ones(len(x))
    params = jaxrot.ContactParams(k_n=1e4, gamma_n=20.0, gamma_t=2.0, mu=0.3)
    dt = jaxrot.contact_duration(params, 1.0, 1.0) / 50
    tight = jaxrot.Scene(radius, mass, dt=dt, capacity_multiplier=1.0)
    roomy = jaxrot.Scene(radius, mass, dt=dt, capacity_multiplier=1.0)

    start = tight.init(x, v, params=params)
    capacity0 = start.neighbors.idx.shape[1]
    end, traj = jaxrot.run(tight, start, params, 3000, record_every=10, chunk_steps=200)
    assert end.neighbors.idx.shape[1] > capacity0  # it overflowed and grew
    assert len(traj) == 300 and np.array_equal(traj.step, np.arange(10, 3001, 10))

    # the same run with room for every neighbour from the start (no overflow possible) agrees
    big = roomy.init(x, v, params=params)
    big = jaxrot.simulate.grow_neighbors(roomy, big, len(x) - 1 - capacity0)
    reference, ref_traj = jaxrot.run(roomy, big, params, 3000, record_every=10, chunk_steps=3000)
    np.testing.assert_allclose(np.asarray(end.x), np.asarray(reference.x), rtol=0, atol=1e-11)
    np.testing.assert_allclose(np.asarray(traj.v), np.asarray(ref_traj.v), rtol=0, atol=1e-10)
    # it really clumped: at its densest, every sphere touched several others
    distance = np.linalg.norm(traj.x[:, :, None] - traj.x[:, None, :], axis=-1)
    touching = (distance < 1.0).sum(axis=(1, 2)) - len(x)  # minus the diagonal
    assert touching.max() / len(x) > 3


def test_collision_across_the_periodic_edge_equals_one_in_the_middle():
    k, gamma = 1e4, 20.0
    dt = damped_impact(k, gamma, 0.5, clamp=False)[1] / 50
    box = (10.0, 10.0, 10.0)
    middle = head_on(dt, k, gamma, clamp=False, box=box, offset=(4.3, 5.0, 5.0))
    # sphere 1 starts beyond x = 10 and is wrapped to the far side: the contact spans the edge
    edge = head_on(dt, k, gamma, clamp=False, box=box, offset=(9.6, 5.0, 5.0))
    assert float(edge[2].x[0, 1, 0]) < 1.0  # the partner really is on the other side
    assert edge[0] == pytest.approx(middle[0], abs=1e-12)
    assert edge[1] == pytest.approx(middle[1], abs=1e-12)
    np.testing.assert_allclose(np.asarray(edge[2].v), np.asarray(middle[2].v), atol=1e-12)


def test_oblique_spinning_collision_across_the_periodic_edge():
    box = np.array([6.0, 6.0, 6.0])
    params = jaxrot.ContactParams(k_n=1e4, gamma_n=10.0, gamma_t=5.0, mu=0.3)
    scene = jaxrot.Scene(np.full(2, 0.5), np.ones(2), box=box, dt=2e-4)
    x = np.array([[0.0, 0, 0], [1.1, 0.4, 0.1]])
    v = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    omega = np.array([[0.0, 0, 5.0], [1.0, 0, 0]])
    results = []
    for shift in (np.array([2.4, 3.0, 3.0]), np.array([5.6, 5.9, 3.0])):
        state = scene.init(x + shift, v, omega, params=params)
        results.append(jaxrot.run(scene, state, params, 1500))
    a, b = results
    np.testing.assert_allclose(np.asarray(a.v), np.asarray(b.v), atol=1e-12)
    np.testing.assert_allclose(np.asarray(a.omega), np.asarray(b.omega), atol=1e-12)
    assert float(jnp.abs(a.omega[0] - omega[0]).max()) > 0.1  # the contact did change the spin


def test_remap_pair_history_follows_partners():
    n = 4
    old_idx = jnp.array([[1, 2, n], [0, n, n], [0, 3, n], [2, n, n]])
    new_idx = jnp.array([[2, 3, 1, n], [n, 0, n, n], [3, n, n, n], [2, 0, n, n]])
    history = 10.0 * old_idx + jnp.arange(n)[:, None]  # a value per (i, partner)
    history = jnp.where(old_idx < n, history, -1.0)
    vec = jnp.stack([history, -history], axis=-1)  # and a (N, K, 2) leaf
    out, out_vec = remap_pair_history((history, vec), old_idx, new_idx)
    expected = jnp.array([[20.0, 0, 10, 0], [0, 1, 0, 0], [32, 0, 0, 0], [23, 0, 0, 0]])
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(out_vec[..., 1], -expected)


# ---- the in-step rebuild against brute force and against jax-md --------------------------


def _listed(idx, n):
    listed = np.zeros((n, n + 1), bool)
    listed[np.arange(n)[:, None], np.asarray(idx)] = True
    return listed[:, :n]


@pytest.mark.parametrize("periodic", [True, False], ids=["periodic", "free space"])
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_rebuild_lists_exactly_the_pairs_within_reach(periodic, dtype):
    from jax_md import partition

    from jaxrot import neighbors

    rng = np.random.default_rng(3)
    n, side = 300, 8.0
    x0 = rng.uniform(0, side, (n, 3))
    radius = rng.uniform(0.3, 0.6, n)
    box = np.full(3, side) if periodic else None
    scene = jaxrot.Scene(radius, np.ones(n), box=box, dt=1e-3, skin=0.3)
    state = scene.init(jnp.asarray(x0, dtype))
    assert state.neighbors.cell_list_fn is not None  # a cell grid, not all pairs
    # moved by up to half a cell, some across the periodic edge (wrapped) or out of the first domain
    x1 = x0 + rng.uniform(-0.7, 0.7, x0.shape)
    x1 = jnp.asarray(np.mod(x1, side) if periodic else x1, dtype)
    reach = scene.cutoff + scene.skin
    ours = neighbors.rebuild_now(scene, state.neighbors, x1)
    assert int(ours.error.code) == 0
    np.testing.assert_array_equal(np.asarray(ours.reference_position), np.asarray(x1))
    idx = np.asarray(ours.idx)
    occupied = idx < n
    assert np.all(occupied[:, :-1] >= occupied[:, 1:])  # rows are front-packed
    # exactly the pairs closer than the reach: brute force ...
    d = np.asarray(x1, float)[:, None] - np.asarray(x1, float)[None]
    if periodic:
        d -= side * np.round(d / side)
    close = (np.sum(d * d, -1) < reach**2) & ~np.eye(n, dtype=bool)
    np.testing.assert_array_equal(_listed(idx, n), close)
    # ... and jax-md's own dense list of the same reach, as sets per row
    displacement = jaxrot.contacts.displacement_fn(box)
    domain = box if periodic else np.ptp(np.asarray(x1), axis=0) + 3 * reach
    origin = 0.0 if periodic else np.asarray(x1).min(axis=0) - reach
    theirs = partition.neighbor_list(displacement, domain, reach, format=partition.Dense).allocate(x1 - origin)
    np.testing.assert_array_equal(_listed(idx, n), _listed(theirs.idx, n))


def test_rebuild_flags_overflow_of_the_list_and_of_the_cells():
    from jaxrot import errors, neighbors

    x, _ = _cluster()
    clumped = jnp.asarray(x.mean(0) + 0.3 * (x - x.mean(0)))  # far more neighbours per sphere, and per cell
    # the pure-JAX rebuild: its cells have slots (the compiled one, the default's on the CPU, sorts
    # into cells without a capacity; its list overflow: tests/test_compiled.py)
    scene = jaxrot.Scene(np.full(len(x), 0.5), np.ones(len(x)), dt=1e-3, capacity=4, pair_kernel="jax")
    state = scene.init(x)
    assert not bool(state.neighbors.did_buffer_overflow)
    tight = neighbors.rebuild_now(scene, state.neighbors, clumped)
    assert int(tight.error.code) & int(neighbors.partition.PEC.NEIGHBOR_LIST_OVERFLOW)
    few_cells = neighbors.allocate(scene, x, capacity=63, cell_capacity=2)
    crowded = neighbors.rebuild_now(scene, few_cells, clumped)
    assert int(crowded.error.code) == int(neighbors.partition.PEC.CELL_LIST_OVERFLOW)
    # in a step both become the neighbour-overflow flag
    assert errors.NEIGHBOR_OVERFLOW & int(errors.flag(crowded.did_buffer_overflow, errors.NEIGHBOR_OVERFLOW))


def test_rebuild_has_no_loop_so_the_steps_cond_costs_nothing_while_it_is_not_taken():
    # A lax.cond whose branch holds a loop made every step of a 32k-sphere scene 2-3x slower
    # under XLA on the CPU, rebuild or not (benchmarks/results/profile_neighbor_update.md).
    from jaxrot import neighbors

    x = np.random.default_rng(0).uniform(0, 8.0, (100, 3))
    scene = jaxrot.Scene(np.full(100, 0.5), np.ones(100), box=np.full(3, 8.0), dt=1e-3, skin=0.2,
                         pair_kernel="jax")  # the pure-JAX rebuild (every backend's)
    nb = scene.init(x).neighbors
    text = jax.jit(lambda nb, x: neighbors.rebuild_now(scene, nb, x)).lower(nb, jnp.asarray(x)).as_text()
    assert "stablehlo.while" not in text
    assert "stablehlo.scatter" in text  # the compaction is there, as scatters


# ---- the capacity bounds ------------------------------------------------------------------


def test_fejes_toth_count_is_exact_for_the_icosahedron():
    from jaxrot.neighbors import _fejes_toth

    icosahedron = math.acos(1 / math.sqrt(5))  # 63.43 degrees between neighbouring vertices
    assert _fejes_toth(icosahedron) == 12 and _fejes_toth(icosahedron * 1.001) == 11
    assert _fejes_toth(math.pi / 2) == 6 and _fejes_toth(2 * math.pi / 3 + 1e-9) == 2


@pytest.mark.parametrize("reach, s", [(1.25, 0.85), (1.1, 0.85), (1.25, 0.765), (2.0, 0.85)])
def test_no_packing_found_exceeds_the_capacity_bound(reach, s):
    from jaxrot.neighbors import capacity_bound, cell_capacity_bound

    bound = capacity_bound(reach, s)
    # an fcc crystal compressed until its neighbours are s apart (the densest packing of equal spheres)
    g = np.stack(np.meshgrid(*[np.arange(-4, 5)] * 3, indexing="ij"), -1).reshape(-1, 3)
    fcc = g[g.sum(axis=1) % 2 == 0] * (s / math.sqrt(2))
    r = np.linalg.norm(fcc, axis=1)
    assert 0 < np.sum((r > 0) & (r < reach)) <= bound
    # greedy random packings: points added around a centre wherever they keep s from all others
    rng = np.random.default_rng(7)
    for _ in range(3):
        points = np.zeros((1, 3))
        for p in rng.uniform(-reach, reach, (20000, 3)):
            if np.linalg.norm(p) < reach and np.min(np.linalg.norm(points - p, axis=1)) >= s:
                points = np.vstack([points, p])
        assert len(points) - 1 <= bound, (len(points) - 1, bound)
    # and in a cell: the fcc crystal's most centres in any cube of side reach
    cells = np.floor((fcc + 100 * reach) / reach).astype(int)
    _, per_cell = np.unique(cells, axis=0, return_counts=True)
    assert per_cell.max() <= cell_capacity_bound([reach] * 3, s)


def test_the_default_capacity_is_the_bound_and_fits_a_dense_scene():
    n = 64
    x, _ = _cluster(n)
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), dt=1e-3)  # skin 0.25, max_overlap 0.3
    state = scene.init(x)
    assert state.neighbors.idx.shape == (n, 30)  # capacity_bound(1.25, 0.85)
    tight = jaxrot.Scene(np.full(n, 0.5), np.ones(n), dt=1e-3, capacity=5)
    assert tight.init(x).neighbors.idx.shape == (n, 5)
    with pytest.raises(ValueError, match="capacity = 0 must be a whole number"):
        jaxrot.Scene(np.full(n, 0.5), np.ones(n), dt=1e-3, capacity=0)
    with pytest.raises(ValueError, match="give capacity or capacity_multiplier, not both"):
        jaxrot.Scene(np.full(n, 0.5), np.ones(n), dt=1e-3, capacity=5, capacity_multiplier=1.5)


def test_importing_jaxrot_leaves_jax_md_s_other_modules_unloaded_and_reachable():
    """`import jaxrot` loads jax-md's partition and what it needs, not the package's __init__ (which builds every
    module, 6-9 s); `import jax_md` afterwards still reaches every submodule, and a name that is no submodule
    runs the __init__ once."""
    import subprocess
    import sys

    script = ("import sys, jaxrot\n"
              "print(sorted({'jax_md.partition', 'jax_md.energy', 'jax_md.rigid_body'} & set(sys.modules)))\n"
              "import jax_md; from jax_md import simulate\n"
              "assert jax_md.energy.soft_sphere_pair and jax_md.rigid_body.RigidBody and simulate.nve\n"
              "print('minimize' in dir(jax_md), 'jax_md.minimize' in sys.modules)\n"
              "try:\n    jax_md.no_such_module\nexcept AttributeError as e:\n    print(e)\n"
              "print('jax_md.minimize' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == ["['jax_md.partition']", "True False",
                                       "module 'jax_md' has no attribute 'no_such_module'", "True"]
