"""Insertion and removal (`jaxrot.pool`): a fixed pool of spheres with an active mask.

Waiting spheres are absent (a scene with them equals one without them, to
roundoff); an inserter places spheres where they touch nothing, at its rate,
lowest index first, on the free sites an independent count finds; an outlet
removes spheres exactly when a closed-form free fall reaches it.
"""

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import errors, io
from jaxrot.pool import Inserter, Outlet, Region

PARAMS = jaxrot.ContactParams(k_n=2e4, gamma_n=5.0, gamma_t=5.0, mu=0.5)
G = 9.81
DT = 2e-4


# ---- waiting spheres are absent ------------------------------------------------------


def test_waiting_spheres_are_absent():
    """27 spheres colliding in a box under gravity, and the same 27 in a pool whose 20 more spheres wait
    right among them (overlapping them, one also a wall): the active spheres' motion is the same to roundoff (measured
    1.0e-15 in x, 6.3e-14 in v over 3000 steps; here 1500, asserted 1e-12), and the waiting ones never move."""
    rng = np.random.default_rng(1)
    lattice = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3) * 1.05 + 1.0
    x = lattice + rng.normal(0, 0.02, lattice.shape)
    v = rng.normal(0, 0.5, lattice.shape)
    m, extra = 27, 20
    radius = np.full(m, 0.5)
    kw = dict(walls=jaxrot.box_walls([0, 0, 0], [4.5, 4.5, 4.5]), gravity=[0, 0, -G], dt=DT)
    plain = jaxrot.Scene(radius, radius**3, **kw)
    r_pool = np.concatenate([radius, np.full(extra, 0.45)])
    pooled = jaxrot.Scene(r_pool, r_pool**3, outlets=[Outlet(([-np.inf] * 3, [np.inf, np.inf, -10.0]))], **kw)
    x_pool = np.concatenate([x, x[:extra] + 0.3])
    x_pool[-1] = [0.2, 2.0, 2.0]  # a waiting sphere overlapping a wall (and an active sphere)
    active = np.arange(m + extra) < m
    a = jaxrot.run(plain, plain.init(x, v=v, params=PARAMS), PARAMS, 1500, chunk_steps=1500)
    b = jaxrot.run(pooled, pooled.init(x_pool, v=np.concatenate([v, v[:extra]]), params=PARAMS, active=active),
                   PARAMS, 1500, chunk_steps=1500)
    assert int(b.error) == 0 and np.all(np.asarray(b.pool.active) == active)
    assert np.abs(np.asarray(b.x)[:m] - np.asarray(a.x)).max() < 1e-12
    assert np.abs(np.asarray(b.v)[:m] - np.asarray(a.v)).max() < 1e-12
    assert np.array_equal(np.asarray(b.x)[m:], x_pool[m:]) and not np.any(np.asarray(b.v)[m:])
    ea, eb = jaxrot.energy(plain, a, PARAMS), jaxrot.energy(pooled, b, PARAMS)
    assert abs(float(ea["total"]) - float(eb["total"])) < 1e-10 * abs(float(ea["total"]))


# ---- a pour ------------------------------------------------------------------------

POUR_N, POUR_COUNT, POUR_RATE, POUR_EVERY = 64, 50, 2000.0, 10
POUR_BOX = ([0.0, 0.0, 0.0], [6.0, 6.0, 40.0])


@pytest.fixture(scope="module")
def pour():
    """64 spheres (radii 0.4-0.5) poured into a box from a region at the top (one layer of 25 sites), 50
    of them, 2000 per unit time, falling at 4 when they enter: 3000 steps, a frame at every try (10 steps)."""
    rng = np.random.default_rng(3)
    radius = rng.uniform(0.4, 0.5, POUR_N)
    inserter = Inserter(Region([0, 0, 20], [6, 6, 21.5]), rate=POUR_RATE, count=POUR_COUNT, velocity=[0, 0, -4],
                        every=POUR_EVERY, seed=7)
    scene = jaxrot.Scene(radius, radius**3, walls=jaxrot.box_walls(*POUR_BOX)[:-1], gravity=[0, 0, -G], dt=DT,
                         inserters=[inserter])
    x = np.tile([3.0, 3.0, 30.0], (POUR_N, 1))  # where the waiting spheres wait: all at one point
    state = scene.init(x, params=PARAMS, active=np.zeros(POUR_N, bool))
    final, traj = jaxrot.run(scene, state, PARAMS, 3000, record_every=POUR_EVERY)
    return scene, state, final, traj


def _entry_gap(x, radius, new, active, box=None):
    """The smallest surface gap between the spheres `new` (N,) bool of one frame x (N, 3) and every other
    active sphere (minimum image in a periodic `box`); inf where nothing else is active."""
    d = x[new][:, None] - x[active][None]
    if box is not None:
        d -= box * np.round(d / box)
    r = np.linalg.norm(d, axis=-1)
    return np.where(r == 0, np.inf, r - radius[new][:, None] - radius[active][None]).min()  # r = 0: itself


def test_inserted_spheres_touch_nothing(pour):
    """Every sphere, at the frame it enters, is clear of every other active sphere and of the walls."""
    scene, _, final, traj = pour
    active = np.asarray(traj.active)
    x = np.asarray(traj.x)
    lower, upper = (np.asarray(a) for a in POUR_BOX)
    entered = 0
    for f in range(len(traj)):
        new = active[f] & ~(active[f - 1] if f else np.zeros(POUR_N, bool))
        if not new.any():
            continue
        entered += new.sum()
        gap = _entry_gap(x[f], scene.radius, new, active[f])
        assert gap > 0, f"frame {f}: a new sphere overlaps another by {-gap:.3g}"
        wall_gap = np.minimum(x[f][new] - lower, upper - x[f][new])[:, :2].min(axis=1), x[f][new][:, 2] - lower[2]
        assert min(g.min() for g in wall_gap) > scene.radius.max(), f"frame {f}: a new sphere touches a wall"
    assert entered == POUR_COUNT == int(final.pool.inserted[0])
    assert int(final.error) == 0


def test_the_inserter_fills_the_free_sites_at_its_rate(pour):
    """At each try the inserter brings in min(due, free sites, waiting) spheres, lowest index first:
    due = floor(rate t) - inserted (at most count), free sites counted here from the frame's positions of
    the spheres already in. The first tries insert floor(rate t) exactly (the sites are free)."""
    scene, _, _, traj = pour
    inserter = scene.inserters[0]
    sites = scene.insertion_sites[0]
    r_max = scene.radius.max()
    clearance = r_max + inserter.jitter(r_max, scene.skin)  # the documented rule: R_j + R_max + a
    active = np.asarray(traj.active)
    x = np.asarray(traj.x)
    count = active.sum(axis=1)
    assert np.array_equal(active, np.arange(POUR_N)[None] < count[:, None]), "the lowest indices first"
    before = 0
    behind = 0
    for f in range(len(traj)):
        t = int(traj.step[f]) * DT
        was = active[f - 1] if f else np.zeros(POUR_N, bool)
        d = np.linalg.norm(sites[:, None] - x[f][was][None], axis=-1)
        free = int(np.sum(~np.any(d < scene.radius[was][None] + clearance, axis=1)))
        due = min(math.floor(POUR_RATE * t + 1e-9), POUR_COUNT) - before
        expect = min(due, free, POUR_N - before)
        assert count[f] - before == expect, f"frame {f} (t = {t:g}): {count[f] - before} in, expected {expect}"
        behind += due > expect
        before = count[f]
    assert count[4] == math.floor(POUR_RATE * 5 * POUR_EVERY * DT)  # free sites at the start
    assert behind > 10  # the test met full sites too (the pour outruns the 25 sites)


def test_a_pour_restarts_from_a_checkpoint(pour, tmp_path):
    """A pour saved at step 1000 and continued from the file to step 2000 equals the uninterrupted one's
    frame there, bit for bit."""
    scene, start, _, traj = pour
    half = jaxrot.run(scene, start, PARAMS, 1000, record_every=POUR_EVERY)[0]  # the fixture's compiled chunk
    path = tmp_path / "pour.npz"
    io.save_checkpoint(path, scene, half, PARAMS)
    again, _ = io.load_checkpoint(path, scene, PARAMS)
    resumed = jaxrot.run(scene, again, PARAMS, 1000, record_every=POUR_EVERY)[0]
    f = int(np.flatnonzero(np.asarray(traj.step) == 2000)[0])
    for name in ("x", "v", "omega", "active"):
        got = resumed.pool.active if name == "active" else getattr(resumed, name)
        assert np.array_equal(np.asarray(got), np.asarray(getattr(traj, name)[f])), name
    assert 0 < int(resumed.pool.inserted[0]) < POUR_N


def test_frames_hold_the_active_spheres(pour, tmp_path):
    """A frame file holds the active spheres, with their indices in the scene ("id")."""
    scene, _, _, traj = pour
    io.write_frames(tmp_path, scene, traj, formats=("extxyz", "vtk"))
    f = len(traj) // 2
    ids = np.flatnonzero(np.asarray(traj.active[f]))
    assert 0 < len(ids) < POUR_N
    for fmt in ("vtk", "extxyz"):
        got = io.read_frames(tmp_path, fmt)[f]
        assert np.array_equal(got["id"], ids), fmt
        tol = 0 if fmt == "vtk" else 5.1e-9  # VTK is binary float64; extended XYZ prints 8 decimals
        np.testing.assert_allclose(got["x"], np.asarray(traj.x[f])[ids], rtol=0, atol=tol, err_msg=fmt)
        np.testing.assert_allclose(got["radius"], scene.radius[ids], rtol=0, atol=tol, err_msg=fmt)


def _small_pour():
    """(scene, state) of 12 spheres, all waiting, poured 500 per unit time into a 3 x 3 box (the vmap tests')."""
    n = 12
    radius = np.full(n, 0.5)
    scene = jaxrot.Scene(radius, radius**3, walls=jaxrot.box_walls([0, 0, 0], [3, 3, 30])[:-1],
                         gravity=[0, 0, -G], dt=DT,
                         inserters=[Inserter(Region([0, 0, 0.8], [3, 3, 3.3]), rate=500.0, velocity=[0, 0, -3],
                                             every=20, seed=1)])
    return scene, scene.init(np.tile([1.5, 1.5, 10.0], (n, 1)), params=PARAMS, active=np.zeros(n, bool))


def test_a_pool_under_vmap_and_grad():
    """Two members of a small pour (their friction differs) under jax.vmap equal the members run one by
    one; a gradient through insertions (d mean height / d k_n) matches central differences (taken by the
    vmapped run, with the members at k_n +- h)."""
    scene, state = _small_pour()

    def height(p):
        s = jaxrot.rollout(scene, state, p, 1500)
        return jnp.sum(jnp.where(s.pool.active, s.x[:, 2], 0.0)) / jnp.sum(s.pool.active), s

    def members(**values):
        return dataclasses.replace(jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (2,)), PARAMS),
                                   **{k: jnp.asarray(v) for k, v in values.items()})

    many = jax.jit(jax.vmap(height))
    one = jax.jit(jax.value_and_grad(height, has_aux=True))  # a member alone, and its gradient
    mus = (0.2, 0.8)
    batched = many(members(mu=mus))[1]
    grads = []
    for i, mu in enumerate(mus):
        (_, alone), g = one(dataclasses.replace(PARAMS, mu=mu))
        grads.append(float(g.k_n))
        assert int(alone.pool.inserted[0]) > 4 and int(alone.error) == 0
        assert np.array_equal(np.asarray(alone.pool.active), np.asarray(batched.pool.active[i]))
        assert np.abs(np.asarray(alone.x) - np.asarray(batched.x[i])).max() < 1e-12
    assert np.abs(np.asarray(batched.x[0]) - np.asarray(batched.x[1])).max() > 1e-6  # the members differ
    k, h = PARAMS.k_n, 20.0
    up, down = np.asarray(many(members(k_n=(k + h, k - h), mu=(mus[0], mus[0])))[0])
    fd = (up - down) / (2 * h)
    assert abs(grads[0]) > 1e-9 and abs(grads[0] - fd) < 1e-3 * abs(fd)


# ---- an outlet ---------------------------------------------------------------------


def test_an_outlet_removes_spheres_when_they_reach_it_and_an_inserter_brings_them_back():
    """Eight spheres fall freely from heights 1..8 onto an outlet z <= 0 (no walls, nothing touches):
    sphere i leaves at the end of the first step n with h_i - g (n dt)^2 / 2 <= 0 (velocity Verlet is
    exact for a constant force), and waits there at rest; the outlet counts the spheres and their mass.
    From t = 1.3 (after the last has left) an inserter asked for 10 brings the 8 back and, the pool
    empty, raises POOL_EMPTY (a warning: the run goes on)."""
    n = 8
    heights = np.arange(1.0, n + 1)
    radius = np.full(n, 0.5)
    mass = np.linspace(1.0, 2.0, n)
    again = Inserter(([0, 0, 5], [8, 8, 7]), rate=1e5, count=10, start=1.3, every=5)
    scene = jaxrot.Scene(radius, mass, gravity=[0, 0, -G], dt=1e-3, inserters=[again],
                         outlets=[Outlet(Region([-np.inf] * 3, [np.inf, np.inf, 0.0]))])
    x = np.stack([2.0 * np.arange(n), np.zeros(n), heights], axis=1)
    with pytest.warns(RuntimeWarning, match="more spheres than the pool had waiting"):
        final, traj = jaxrot.run(scene, scene.init(x, params=PARAMS), PARAMS, 1400, record_every=1,
                                 chunk_steps=1400)
    steps = np.asarray(traj.step)
    leaves = np.array([math.ceil(math.sqrt(2 * h / G) / scene.dt - 1e-9) for h in heights])
    assert leaves.max() < 1300
    for i in range(n):
        gone = ~np.asarray(traj.active[:, i])
        assert steps[np.argmax(gone)] == leaves[i] and gone[(steps >= leaves[i]) & (steps < 1300)].all()
    last = leaves[-1] - 1  # frame index of the last removal
    z_at_exit = heights - 0.5 * G * (leaves * scene.dt) ** 2
    assert np.allclose(np.asarray(traj.x)[last, :, 2], z_at_exit, rtol=0, atol=1e-12)
    assert not np.any(np.asarray(traj.v)[last])
    assert int(final.pool.removed[0]) == n
    assert np.isclose(float(final.pool.removed_mass[0]), mass.sum(), rtol=1e-14)
    assert int(final.pool.inserted[0]) == n and np.asarray(final.pool.active).all()
    assert int(final.error) & errors.POOL_EMPTY and not int(final.error) & errors.FATAL
    assert np.all(np.asarray(final.x)[:, 2] > 4)  # back in the inserter's region, falling


@pytest.mark.slow  # CI's budget
def test_a_float32_pour_in_a_periodic_box_with_two_inserters_and_an_outlet():
    """80 spheres poured in float32 into a periodic box (a floor, an outlet strip on it) by two inserters at
    two heights: nothing overlaps at insertion across the periodic images, every centre stays in the box,
    the outlet takes spheres out and the inserters bring them back (measured: 70 + 40 in, 30 out over
    10000 steps)."""
    n = 80
    rng = np.random.default_rng(2)
    radius = rng.uniform(0.45, 0.5, n)
    box = np.array([8.0, 8.0, 24.0])
    scene = jaxrot.Scene(radius, radius**3, box=box, walls=[jaxrot.Plane((0, 0, 1.0), (0, 0, 1))],
                         gravity=[0, 0, -G], dt=DT,
                         inserters=[Inserter(([0, 0, 12], [8, 8, 14]), rate=300.0, velocity=[0, 0, -3], seed=1),
                                    Inserter(([0, 0, 16], [8, 8, 18]), rate=300.0, velocity=[0, 0, -3], seed=2)],
                         outlets=[Outlet(([0, 0, 1.0], [2.0, 8, 1.6]))])
    state = scene.init(np.tile([4.0, 4.0, 20.0], (n, 1)).astype(np.float32), params=PARAMS,
                       active=np.zeros(n, bool))
    assert state.x.dtype == jnp.float32 and state.x_lo is not None
    final, traj = jaxrot.run(scene, state, PARAMS, 10000, record_every=100)
    active, x = np.asarray(traj.active), np.asarray(traj.x, float)
    assert int(final.error) == 0 and int(final.pool.removed[0]) > 0 and np.all(np.asarray(final.pool.inserted) > 10)
    assert np.all((x >= 0) & (x < box))
    for f in range(1, len(traj)):
        new = active[f] & ~active[f - 1]
        if new.any():
            gap = _entry_gap(x[f], radius, new, active[f], box)
            assert gap > 0, f"frame {f}: a new sphere overlaps another by {-gap:.3g}"


@pytest.mark.slow  # CI's budget
def test_vmapped_members_that_try_on_other_steps_insert_only_on_their_own():
    """Under jax.vmap a try of one member runs the insertion for all (one cond): a member five steps
    behind (its tries on other steps) and one whose pool is full must come out as they do alone."""
    scene, empty = _small_pour()
    behind = empty.replace(step=jnp.asarray(5, jnp.int32))
    lattice = np.stack(np.meshgrid([0.75, 2.25], [0.75, 2.25], 0.6 + 1.1 * np.arange(3), indexing="ij"), -1)
    full = scene.init(lattice.reshape(-1, 3), params=PARAMS)
    stacked = jaxrot.ensemble.stack_states(scene, [empty, behind, full])  # one grid for all
    run = jax.jit(lambda s: jaxrot.rollout(scene, s, PARAMS, 600))
    batched = jax.jit(jax.vmap(lambda s: jaxrot.rollout(scene, s, PARAMS, 600)))(stacked)
    for i in range(3):
        alone = run(jaxrot.ensemble.member(stacked, i))
        assert np.array_equal(np.asarray(alone.pool.active), np.asarray(batched.pool.active[i])), i
        assert int(alone.pool.inserted[0]) == int(batched.pool.inserted[i, 0]), i
        assert np.abs(np.asarray(alone.x) - np.asarray(batched.x[i])).max() < 1e-12, i
    assert min(int(batched.pool.inserted[k, 0]) for k in (0, 1)) > 0 and int(batched.pool.inserted[2, 0]) == 0


def test_a_sphere_taken_out_of_a_column_in_contact_leaves_no_contact_behind():
    """Three spheres stacked on a floor, in contact, with a tangential spring (a history law); an outlet
    around the middle one takes it out at the end of the first step. From then on the top sphere falls
    freely (velocity Verlet is exact for a constant force: z to 1e-12, 2000 steps, 0.78 down), the list
    holds no pair with the middle one, and the pair history holds nothing for it."""
    from jaxrot import laws

    law, params = laws.from_lammps("hooke 2e4 20 tangential linear_history 1e4 0.5 0.5")
    radius = np.full(3, 0.5)
    scene = jaxrot.Scene(radius, np.ones(3), walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], gravity=[0, 0, -G],
                         dt=DT, law=law, outlets=[Outlet(([-0.3, -1, 1.2], [0.3, 1, 1.8]))])
    x = np.array([[0, 0, 0.5], [0, 0, 1.5], [0.6, 0, 2.3]])  # the top one on the middle one's shoulder
    final, traj = jaxrot.run(scene, scene.init(x, v=[[0, 0, 0], [0, 0, 0], [0.1, 0, 0]], params=params), params,
                             2000, record_every=1, chunk_steps=2000)
    active = np.asarray(traj.active)
    assert active[0].tolist() == [True, False, True] and (active[:, 1] == False).all()  # noqa: E712
    z = np.asarray(traj.x)[:, 2, 2]
    t = (np.asarray(traj.step) - 1) * DT  # from the first step's end
    v1 = float(traj.v[0, 2, 2])
    apart = np.linalg.norm(np.asarray(traj.x)[:, 2] - np.asarray(traj.x)[:, 0], axis=1)
    falling = (apart > 1.0 + 1e-9) & (z > 0.5 + 1e-9)  # touching neither the bottom sphere nor the floor
    landed = np.flatnonzero(~falling)
    if landed.size:
        falling[landed[0]:] = False
    assert falling.sum() > 1900
    free = z[0] + v1 * t - 0.5 * G * t**2
    assert np.abs(z[falling] - free[falling]).max() < 1e-12
    assert not np.any(np.asarray(final.neighbors.idx) == 1)
    pair_history = final.history[0]
    for leaf in jax.tree_util.tree_leaves(pair_history):
        assert not np.any(np.asarray(leaf)[1])  # the middle sphere's own row
    assert int(final.error) == 0


@pytest.mark.slow  # CI's budget
def test_an_inserter_keeps_clear_of_a_moving_wall():
    """A floor rising at 2 through the inserter's region: each try refuses the sites the floor has reached
    (checked in the step, where the wall is at that time), so every sphere enters at least a radius above
    the floor, and the sites below it stay empty."""
    n = 40
    radius = np.full(n, 0.5)
    floor = jaxrot.Plane((0, 0, 0), (0, 0, 1), motion=jaxrot.walls.Rigid(velocity=(0, 0, 2.0)))
    scene = jaxrot.Scene(radius, radius**3, walls=[floor], dt=DT,
                         inserters=[Inserter(([0, 0, 0.5], [6, 6, 6.5]), rate=20.0, velocity=[0, 0, 4], every=20)])
    state = scene.init(np.tile([3.0, 3.0, 20.0], (n, 1)), params=PARAMS, active=np.zeros(n, bool))
    final, traj = jaxrot.run(scene, state, PARAMS, 10000, record_every=20)
    active, x = np.asarray(traj.active), np.asarray(traj.x)
    t = np.asarray(traj.step) * DT
    entries = []  # (time, height) of each sphere as it enters
    for f in range(1, len(traj)):
        new = active[f] & ~active[f - 1]
        entries += [(t[f], z) for z in x[f][new][:, 2]]
        if new.any():
            assert (x[f][new][:, 2] - 2.0 * t[f]).min() >= 0.5, f"frame {f}: a sphere entered into the floor"
    when, height = np.array(entries).T
    assert len(entries) == n and int(final.error) == 0
    # the low rows took spheres early, and the tries went on while the floor rose past them
    assert height[when < 0.3].min() < 1.5 and when.max() > 1.5 and height[when > 1.5].min() > 3.5


def test_the_insertion_sites_are_a_lattice_clear_of_the_walls():
    """Sites 2 R + 3 a apart (a = min(R, skin) / 4), a radius plus a inside the region's faces; a still wall
    drops the sites nearer than R + a. R = 0.5, skin 0.25: a = 1/16, spacing 1.1875; a region 6 x 6 x 1.5
    holds 5 x 5 x 1, and a plane x = 1 leaves the four columns at x >= 1.75."""
    radius = np.full(4, 0.5)
    inserter = Inserter(([0, 0, 20], [6, 6, 21.5]), rate=1.0)
    sites = jaxrot.Scene(radius, radius, dt=1e-3, inserters=[inserter]).insertion_sites[0]
    assert sites.shape == (25, 3)
    gaps = np.linalg.norm(sites[:, None] - sites[None], axis=-1)[np.triu_indices(25, 1)]
    assert np.isclose(gaps.min(), 1.1875, rtol=0, atol=1e-12)
    assert np.allclose(sorted(set(sites[:, 0])), 0.5625 + 1.1875 * np.arange(5), rtol=0, atol=1e-12)
    assert np.allclose(sites[:, 2], 20.5625, rtol=0, atol=1e-12)
    wall = jaxrot.Plane((1.0, 0, 0), (1.0, 0, 0))
    kept = jaxrot.Scene(radius, radius, dt=1e-3, walls=[wall], inserters=[inserter]).insertion_sites[0]
    assert kept.shape == (20, 3) and kept[:, 0].min() == sites[:, 0][sites[:, 0] > 1].min()


# ---- refusals ----------------------------------------------------------------------


def test_bad_pools_are_refused_with_what_to_change():
    radius = np.full(4, 0.5)
    walls = jaxrot.box_walls([0, 0, 0], [4, 4, 4])
    ok = Inserter(([0, 0, 0], [4, 4, 4]), rate=10.0)
    cases = [
        (lambda: Inserter(([0, 0, 0], [1, 1, 1]), rate=10.0).sites(0.5, 0.25), "too small for spheres"),
        (lambda: Inserter(([0, 0, 0], [4, 4, np.inf]), rate=10.0), "must be finite"),
        (lambda: Inserter(([0, 0, 0], [4, 4, 4]), rate=0.0), "rate = 0.0"),
        (lambda: Inserter(([0, 0, 0], [4, 4, 4]), rate=1.0, count=0), "count = 0"),
        (lambda: Inserter(([0, 0, 0], [4, 4, 4]), rate=1.0, every=1.5), "every = 1.5"),
        (lambda: Outlet(([0, 0, 0], [0, 1, 1])), "lower < upper"),
        (lambda: Outlet("floor"), "Region or a pair"),
        (lambda: jaxrot.Scene(radius, radius, dt=1e-3, inserters=[Outlet(([0, 0, 0], [1, 1, 1]))]),
         r"inserters\[0\] is of type Outlet"),
        (lambda: jaxrot.Scene(radius, radius, dt=1e-3, inserters=ok), "must be a list"),
        (lambda: jaxrot.Scene(radius, radius, dt=1e-3, box=[4, 4, 4], inserters=[
            Inserter(([0, 0, 0], [5, 4, 4]), rate=1.0)]), "longer than the periodic box"),
        (lambda: jaxrot.Scene(radius, radius, dt=1e-3, inserters=[ok], outlets=[Outlet(([0, 0, 0], [9, 9, 1]))]),
         r"lie in outlets\[0\]"),
        (lambda: jaxrot.run(jaxrot.Scene(radius, radius, dt=1e-3, inserters=[ok]),
                            jaxrot.Scene(radius, radius, dt=1e-3).init(np.eye(4, 3) * 3), PARAMS, 1),
         "its state needs a pool"),
        (lambda: jaxrot.Scene(radius, radius, dt=1e-3, walls=walls,
                              inserters=[Inserter(([10, 10, 10], [14, 14, 14]), rate=1.0)]), "clear of the walls"),
        (lambda: jaxrot.Scene(radius, radius, dt=1e-3).init(np.eye(4, 3) * 3, active=np.ones(4, bool) & False),
         "no inserters or outlets"),
        (lambda: jaxrot.Scene(radius, radius, dt=1e-3, inserters=[ok]).init(np.eye(4, 3) * 3, active=np.ones(3, bool)),
         "must be 4 booleans"),
    ]
    for make, message in cases:
        with pytest.raises(ValueError, match=message):
            make()


def test_calibrating_windows_of_a_pool_is_refused():
    from jaxrot import calibrate

    radius = np.full(2, 0.5)
    scene = jaxrot.Scene(radius, radius, dt=1e-3, outlets=[Outlet(([0, 0, -5], [1, 1, -4]))])
    observed = jaxrot.Trajectory(*(np.zeros((3, 2, k)) for k in (3, 3, 4, 3, 3, 3)), step=np.arange(3))
    with warnings.catch_warnings(), pytest.raises(ValueError, match="restart its inserters' clocks"):
        calibrate.windowed_residuals(scene, observed, 1, 1)


def test_a_scene_file_pours_and_drains():
    """[[inserters]] and [[outlets]] in a scene file build the scene's pool; the spheres wait until
    inserted (spheres.active says how many take part at the start, on a lattice in the box or in
    spheres.lower - spheres.upper)."""
    import tomllib

    from jaxrot import config

    text = """
gravity = [0.0, 0.0, -9.81]
[spheres]
count = 40
radius = [0.4, 0.5]
{active}
[box]
lower = [0.0, 0.0, 0.0]
upper = [6.0, 6.0, 20.0]
[[inserters]]
lower = [0.0, 0.0, 15.0]
upper = [6.0, 6.0, 18.0]
rate = 200.0
count = 30
velocity = [0.0, 0.0, -1.0]
[[outlets]]
lower = [-inf, -inf, -inf]
upper = [inf, inf, -1.0]
[contact]
restitution = 0.5
contact_time = 0.01
[time]
dt_fraction = 0.02
steps = 1000
[output]
every = 100
"""
    c = config.validate(tomllib.loads(text.format(active="")), "scene.toml")
    scene, x, v, params = config.build(c, ".")
    inserter, outlet = scene.inserters[0], scene.outlets[0]
    assert (inserter.rate, inserter.count, inserter.velocity.tolist()) == (200.0, 30, [0.0, 0.0, -1.0])
    assert outlet.region.upper.tolist() == [np.inf, np.inf, -1.0] and np.isneginf(outlet.region.lower).all()
    assert not config.start_active(c, scene.n).any()
    state = scene.init(x, v, params=params, active=config.start_active(c, scene.n))
    assert not np.asarray(state.pool.active).any()
    c = config.validate(tomllib.loads(text.format(active="active = 10")), "scene.toml")
    scene, x, v, params = config.build(c, ".")
    active = config.start_active(c, scene.n)
    assert active.sum() == 10 and active[:10].all()
    assert np.all(x[:10, 2] < 15.0) and np.all(x[10:] == [3.0, 3.0, 16.5])  # the lattice; the waiting ones
    inside = "active = 10\nlower = [1.0, 1.0, 2.0]\nupper = [5.0, 5.0, 9.0]"  # the lattice's own region
    c = config.validate(tomllib.loads(text.format(active=inside)), "scene.toml")
    x = config.build(c, ".")[1]
    assert np.all((x[:10] > [1, 1, 2]) & (x[:10] < [5, 5, 9]))
    with pytest.raises(config.ConfigError, match="give both lower and upper"):
        config.validate(tomllib.loads(text.format(active="lower = [1.0, 1.0, 2.0]")), "scene.toml")
    no_pool = text.format(active="active = 10").split("[[inserters]]")[0] + "[contact]" + text.split("[contact]")[1]
    with pytest.raises(config.ConfigError, match="'spheres.active' needs"):
        config.validate(tomllib.loads(no_pool), "scene.toml")
