"""Hard cases where naive DEM codes break: long rests, long undamped runs, float32 far from the
origin, stiff friction, 10x size ratios, corners, periodic edges in contact, repeated overflows.

(Large overlaps, non-finite values, angular momentum and collisions across the periodic edge
are covered in test_errors.py, test_angular_momentum.py and test_neighbors.py.)
"""

import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from helpers import damped_impact
from jaxrot import stability

R, M, G, K = 0.5, 1.0, 9.81, 1e5
T_WALL = math.pi * math.sqrt(M / K)  # sphere-wall contact duration scale
FLOOR = jaxrot.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
REST = jaxrot.ContactParams(k_n=K, gamma_n=2 * 0.5 * math.sqrt(K * M), gamma_t=20.0, mu=0.5)  # zeta 0.5 on a wall


def total_energy(scene, state, params):
    return float(jaxrot.energy(scene, state, params)["total"])


# ---- at rest for a long time --------------------------------------------------------

RESTING = jaxrot.Scene([R], [M], walls=[FLOOR], gravity=[0, 0, -G], dt=T_WALL / 50)


@pytest.mark.parametrize("dtype, creep, jitter", [(np.float64, 1e-15, 1e-13), (np.float32, 1e-7, 1e-5)])
def test_sphere_resting_on_a_floor_for_1e5_steps(dtype, creep, jitter):
    z_rest = R - M * G / K
    state = RESTING.init(np.array([[0.0, 0.0, z_rest]], dtype), params=REST)
    e0 = total_energy(RESTING, state, REST)
    _, traj = jaxrot.run(RESTING, state, REST, 100_000, record_every=1000, chunk_steps=20_000)
    x, v = np.asarray(traj.x, float), np.asarray(traj.v, float)
    assert np.abs(x[:, 0] - [0.0, 0.0, z_rest]).max() <= creep  # no creep: float32 stays within one ulp
    assert np.abs(v).max() <= jitter
    for frame in (19, -1):  # no energy gain, after 20000 steps and at the end
        assert total_energy(RESTING, traj_state(state, traj, frame), REST) <= e0 + 10 * np.finfo(dtype).eps * abs(e0)


def traj_state(state, traj, frame=-1):
    """The state of one recorded frame (enough for the energy)."""
    return state.replace(x=jnp.asarray(traj.x[frame]), v=jnp.asarray(traj.v[frame]), omega=jnp.asarray(traj.omega[frame]))


def pyramid():
    """A square pyramid of 14 spheres (3x3, 2x2, 1) in a box whose side walls hold the base layer."""
    base = [(i, j, R) for i in (-1, 0, 1) for j in (-1, 0, 1)]
    h = math.sqrt(0.5)  # a sphere in the hollow of four touching ones sits sqrt(1/2) diameters higher
    middle = [(i, j, R + h) for i in (-0.5, 0.5) for j in (-0.5, 0.5)]
    top = [(0.0, 0.0, R + 2 * h)]
    x = np.array(base + middle + top)
    walls = [FLOOR] + [jaxrot.Plane(p, n) for p, n in [
        ((-1.5, 0, 0), (1, 0, 0)), ((1.5, 0, 0), (-1, 0, 0)), ((0, -1.5, 0), (0, 1, 0)), ((0, 1.5, 0), (0, -1, 0))]]
    scene = jaxrot.Scene(np.full(len(x), R), np.full(len(x), M), walls=walls, gravity=[0, 0, -G],
                         dt=math.pi * math.sqrt(0.5 * M / K) / 50)
    return scene, x


PILE, PILE_X = pyramid()


def settled_pile():
    state = PILE.init(PILE_X, params=REST)
    return jaxrot.run(PILE, state, REST, 4_000, chunk_steps=4_000)  # settles in a few hundred steps


def test_dense_pile_under_gravity_stays_at_rest_for_1e5_steps():
    state = settled_pile()
    # it is a real pile: the top sphere is held by the four below it, 14 + 16 + 4 + 5 ... contacts
    assert float(jaxrot.contacts_per_sphere(PILE, state)) > 2.5
    e0 = total_energy(PILE, state, REST)
    # frames every 1000 steps for the first 10000, every 10000 after
    _, traj = jaxrot.run(PILE, state, REST, 100_000, record_every=1000, chunk_steps=50_000)
    frames = list(range(10)) + list(range(19, len(traj), 10))
    drift = np.abs(np.asarray(traj.x) - np.asarray(state.x)).max()
    assert drift < 1e-12 and np.abs(np.asarray(traj.v)).max() < 1e-11 and np.abs(np.asarray(traj.omega)).max() < 1e-10
    assert max(total_energy(PILE, traj_state(state, traj, k), REST) for k in frames) <= e0 + 1e-12 * abs(e0)


# ---- an undamped dense packing, long -----------------------------------------------


def test_undamped_dense_packing_keeps_its_energy_for_10000_steps():
    import sys
    import pathlib

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "benchmarks" / "peer"))
    from fcc import fcc_lattice

    x, box = fcc_lattice(3, 0.99)  # 108 spheres, each touching 12
    rng = np.random.default_rng(5)
    v = rng.normal(0.0, 2.0, x.shape)
    v -= v.mean(0)
    params = jaxrot.ContactParams(k_n=K)
    dt = float(jaxrot.contact_duration(params, M, M)) / 50
    scene = jaxrot.Scene(np.full(len(x), R), np.full(len(x), M), box=box, dt=dt, friction=False, orientation=None,
                         skin=0.1)
    state = scene.init(x, v, params=params)
    e0 = total_energy(scene, state, params)
    energies = []
    for _ in range(20):
        state = jaxrot.run(scene, state, params, 500, chunk_steps=500)
        energies.append(total_energy(scene, state, params))
    energies = np.array(energies) / e0 - 1
    assert float(jaxrot.contacts_per_sphere(scene, state)) > 8  # still a dense, mostly touching packing
    # velocity Verlet: a bounded O(dt^2) fluctuation (2e-4 at t_c/50, benchmarks/accuracy.py), no drift
    assert np.abs(energies).max() < 1e-3
    assert abs(energies[-5:].mean() - energies[:5].mean()) < 2e-4


# ---- float32 far from the origin ----------------------------------------------------

OBLIQUE = jaxrot.ContactParams(k_n=1e4, gamma_n=10.0, gamma_t=5.0, mu=0.3)
OBLIQUE_SCENE = jaxrot.Scene([0.5, 0.5], [1.0, 1.0], dt=float(jaxrot.contact_duration(OBLIQUE, 1.0, 1.0)) / 200)


def oblique_collision(offset, dtype, compensated=True):
    """Relative velocity and spins after an oblique, spinning, frictional collision shifted by `offset`.

    The positions are multiples of 2^-7, so that shifted by up to 10^4 they are exact in float32:
    every run starts from the same collision. `compensated=False` drops the float32 positions'
    low parts (`State.x_lo`), the simulator without its compensated positions.
    """
    x = np.array([[0.0, 0, 0], [1.0234375, 0.296875, 0.1015625]]) + np.asarray(offset)
    v = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    omega = np.array([[0.0, 0, 5.0], [1.0, 0, 0]])
    scene = OBLIQUE_SCENE
    state = scene.init(x.astype(dtype), v.astype(dtype), omega.astype(dtype), params=OBLIQUE)
    if not compensated:
        state = state.replace(x_lo=None)
    final = jaxrot.run(scene, state, OBLIQUE, 2400)
    return np.asarray(final.v[1] - final.v[0], float), np.asarray(final.omega, float)


def test_float32_collision_far_from_the_origin_is_as_accurate_as_at_it():
    # dt = t_c/200: a step's drift v dt = 1.1e-4 is below float32's spacing 4.9e-4 at 10^4 radii
    ref_v, ref_omega = oblique_collision((0, 0, 0), np.float64)
    assert np.abs(ref_omega - [[0, 0, 5.0], [1.0, 0, 0]]).max() > 0.5  # the friction changed the spins
    scale_v, scale_omega = np.abs(ref_v).max(), np.abs(ref_omega).max()

    def error(offset, **kw):
        v, omega = oblique_collision(offset, np.float32, **kw)
        return max(np.abs(v - ref_v).max() / scale_v, np.abs(omega - ref_omega).max() / scale_omega)

    near, far_1e3, far_1e4 = (error(o) for o in ((0, 0, 0), (500.0, -500.0, 500.0), (5000.0, -5000.0, 5000.0)))
    # measured 8e-7, 1.3e-6, 1.1e-6 against float64: the compensated positions keep float32's own
    # arithmetic error wherever the collision is; bound with a margin of ~8x
    assert near < 1e-5 and far_1e3 < 1e-5 and far_1e4 < 1e-5, (near, far_1e3, far_1e4)
    # without the low parts the drift is lost there (measured 0.4% at 10^3 radii, 243% at 10^4)
    assert error((5000.0, -5000.0, 5000.0), compensated=False) > 0.5


# ---- strong viscous friction --------------------------------------------------------


def sliding_with_rate(z, damping_velocity="half_step", n_steps=1500):
    """A sphere sliding on a floor with gamma_t set so that lambda dt = z (lambda = 7 gamma_t / (2 m))."""
    dt = T_WALL / 50
    gamma_t = z * 2 * M / (7 * dt)
    params = jaxrot.ContactParams(k_n=K, gamma_n=REST.gamma_n, gamma_t=gamma_t, mu=0.5)
    scene = jaxrot.Scene([R], [M], walls=[FLOOR], gravity=[0, 0, -G], dt=dt, damping_velocity=damping_velocity)
    assert stability.tangential_rate(params, M, R) * dt == pytest.approx(z, rel=1e-12)
    expected = stability.time_step_warnings(scene, params)
    with warnings.catch_warnings(record=True) as caught:  # init and run warn as time_step_warnings says
        warnings.simplefilter("always")
        state = scene.init([[0.0, 0.0, R - M * G / K]], v=[[1.0, 0, 0]], params=params)
        _, traj = jaxrot.run(scene, state, params, n_steps, record_every=1)
    assert [str(w.message) for w in caught] == 2 * expected, [str(w.message) for w in caught]
    slip = np.asarray(traj.v[:, 0, 0]) - R * np.asarray(traj.omega[:, 0, 1])
    return scene, params, slip, np.asarray(traj.v[:, 0, 0]), np.asarray(traj.force[:, 0, 0])


STRONG_SCENES = {}


@pytest.mark.parametrize("damping_velocity, z, expected", [
    ("half_step", 0.5, "monotone"), ("half_step", 1.5, "flips, decays"), ("half_step", 3.0, "chatter"),
    ("predicted", 0.5, "monotone"), ("predicted", 0.9, "flips, decays"), ("predicted", 1.2, "chatter"),
])
def test_strong_viscous_friction_is_detected_where_it_chatters(damping_velocity, z, expected):
    scene, params, slip, v, f_t = sliding_with_rate(z, damping_velocity)
    flips = int(np.sum(np.sign(slip[1:]) * np.sign(slip[:-1]) < 0))
    advice = stability.time_step_warnings(scene, params)
    if expected == "monotone":
        assert flips == 0 and abs(slip[-1]) < 1e-12 and advice == []
    elif expected == "flips, decays":
        assert flips > 3 and abs(slip[-1]) < 1e-12
        assert len(advice) == 1 and "changes sign every step" in advice[0]
    else:
        # the viscous branch overshoots and the Coulomb cap catches it: the friction force flips
        # sign every step for ever and a spurious slip (a few Coulomb steps) never decays
        force_flips = int(np.sum(np.sign(f_t[-101:-1]) * np.sign(f_t[-100:]) < 0))
        assert force_flips >= 90
        assert 1e-5 < np.abs(slip[-100:]).min() and np.abs(slip[-100:]).max() < 10 * 3.5 * 0.5 * G * scene.dt
        assert len(advice) == 1 and "only the Coulomb cap" in advice[0]
    assert v[-1] == pytest.approx(5 / 7, abs=1e-2)  # in every case the sphere ends up (nearly) rolling


# ---- sizes differing by 10x -----------------------------------------------------------


def test_small_spheres_never_miss_a_large_one():
    r_big, r_small = 1.0, 0.1
    radius = np.array([r_big, r_small, r_small, r_small])
    mass = radius**3  # equal density
    params = jaxrot.ContactParams(k_n=1e4)  # elastic, frictionless: hard-sphere scattering is the reference
    dt = float(jaxrot.contact_duration(params, mass[1], mass[0])) / 50
    scene = jaxrot.Scene(radius, mass, dt=dt)
    sigma = r_big + r_small
    impact = np.array([0.0, 0.6, 1.05])  # impact parameters: head on, oblique, grazing (b / sigma = 0.95)
    speed, start = 20.0, 2.7  # beyond the list's reach 2 max(R) + skin = 2.5: found only on the way
    x = np.zeros((4, 3))
    v = np.zeros((4, 3))
    for k, (axis, side) in enumerate(((0, 1), (1, 2), (2, 0))):  # along x, y, z, offset along another axis
        x[k + 1, axis], x[k + 1, side] = -start, impact[k]
        v[k + 1, axis] = speed
    state = scene.init(x, v, params=params)
    assert not np.any(np.asarray(state.neighbors.idx[1:]) == 0)  # not yet neighbours of the big one
    final = jaxrot.run(scene, state, params, int(2 * start / speed / dt))
    v_end = np.asarray(final.v)
    for k in range(3):
        u = v_end[k + 1]
        deflection = math.acos(np.clip(u[(0, 1, 2)[k]] / np.linalg.norm(u), -1, 1))
        hard_sphere = math.pi - 2 * math.asin(impact[k] / sigma)
        assert deflection == pytest.approx(hard_sphere, abs=0.02), k  # every one hit, at the right angle
    # head on: the elastic two-body result, v' = v (m_s - m_b) / (m_s + m_b)
    assert v_end[1, 0] == pytest.approx(speed * (mass[1] - mass[0]) / (mass[1] + mass[0]), rel=1e-3)
    ke = lambda vv: 0.5 * np.sum(mass * np.sum(vv**2, axis=1))
    assert ke(v_end) == pytest.approx(ke(v), rel=1e-4)


# ---- a corner ---------------------------------------------------------------------------

WALL_X = jaxrot.Plane((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))


def test_sphere_resting_in_a_corner_holds_both_overlaps():
    g = np.array([-3.0, 0.0, -9.0])  # tilted gravity presses it into both walls
    scene = jaxrot.Scene([R], [M], walls=[FLOOR, WALL_X], gravity=g, dt=T_WALL / 50)
    x0 = np.array([[R + M * g[0] / K, 0.0, R + M * g[2] / K]])  # the overlaps m g_x / k and m g_z / k
    state = scene.init(x0, params=REST)
    np.testing.assert_allclose(np.asarray(state.force), 0.0, atol=1e-10)  # in equilibrium (to roundoff of k x)
    state = jaxrot.run(scene, state, REST, 20_000)
    np.testing.assert_allclose(np.asarray(state.x), x0, rtol=0, atol=1e-14)
    assert np.abs(np.asarray(state.v)).max() < 1e-12 and np.abs(np.asarray(state.omega)).max() < 1e-12


@pytest.mark.parametrize("friction", [False, True])
def test_diagonal_impact_into_a_corner(friction):
    params = jaxrot.ContactParams(k_n=K, gamma_n=REST.gamma_n, gamma_t=REST.gamma_t, mu=REST.mu)
    e_exact, t_c = damped_impact(K, REST.gamma_n, M, clamp=False)
    dt = t_c / 50
    scene = jaxrot.Scene([R], [M], walls=[FLOOR, WALL_X], dt=dt, friction=friction)
    gap = 0.5 * t_c + 0.3 * dt
    state = scene.init([[R + gap, 0.0, R + gap]], v=[[-1.0, 0.0, -1.0]], params=params)
    final = jaxrot.run(scene, state, params, int(3 * t_c / dt))
    v, omega = np.asarray(final.v[0]), np.asarray(final.omega[0])
    assert float(final.x[0, 0]) > R and float(final.x[0, 2]) > R  # it left both walls
    assert v[0] == pytest.approx(v[2], rel=1e-12)  # the corner is symmetric
    assert abs(v[1]) < 1e-14
    if friction:
        # each wall's friction spins it one way about y, by symmetry exactly as much as the other undoes
        assert np.abs(omega).max() < 1e-10
        assert 0 < v[0] < e_exact  # friction along the other wall's normal takes some of the rebound
    else:
        # two independent wall collisions: each normal component rebounds with e (first-order bound)
        assert v[0] == pytest.approx(e_exact, abs=dt / t_c)


# ---- crossing a periodic edge while in contact ------------------------------------------

BOX = np.array([6.0, 6.0, 6.0])
PERIODIC_FLOOR = jaxrot.Scene([R], [M], box=BOX, walls=[jaxrot.Plane((0, 0, 1.0), (0, 0, 1))], gravity=[0, 0, -G],
                              dt=T_WALL / 50)


def test_sphere_rolling_across_the_periodic_edge_on_a_floor():
    results = []
    for x_start in (2.0, 5.7):  # the second crosses x = 6 while sliding on the floor
        state = PERIODIC_FLOOR.init([[x_start, 3.0, 1.0 + R - M * G / K]], v=[[2.0, 0, 0]], params=REST)
        _, traj = jaxrot.run(PERIODIC_FLOOR, state, REST, 2000, record_every=20)
        results.append(traj)
    middle, edge = results
    assert float(edge.x[-1, 0, 0]) < 1.0  # it did wrap
    shift = np.mod(np.asarray(edge.x) - np.asarray(middle.x), BOX)
    np.testing.assert_allclose(np.where(shift > 3, shift - 6, shift), np.broadcast_to([-2.3, 0, 0], shift.shape), atol=1e-12)
    np.testing.assert_allclose(np.asarray(edge.v), np.asarray(middle.v), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(edge.omega), np.asarray(middle.omega), rtol=0, atol=1e-12)
    assert float(middle.v[-1, 0, 0]) == pytest.approx(10 / 7, rel=1e-6)  # rolling at 5/7 v0


PERIODIC_PAIR = jaxrot.Scene(np.full(2, R), np.full(2, M), box=BOX, dt=float(jaxrot.contact_duration(OBLIQUE, M, M)) / 50)


def test_pair_in_contact_drifting_across_the_periodic_edge():
    t_c = float(jaxrot.contact_duration(OBLIQUE, M, M))
    drift, v_rel = 20.0, 1.0  # the pair moves 20 t_c = 0.6 length units during its 1 t_c contact... and more
    runs = []
    for x0 in (1.0, 5.1):
        x = np.array([[x0, 3.0, 3.0], [x0 + 2 * R + 0.5 * v_rel * t_c, 3.2, 3.0]])
        v = np.array([[drift + v_rel / 2, 0, 0], [drift - v_rel / 2, 0, 0]])
        state = PERIODIC_PAIR.init(x, v, omega=[[0, 0, 3.0], [0, 0, 0]], params=OBLIQUE)
        _, traj = jaxrot.run(PERIODIC_PAIR, state, OBLIQUE, 200, record_every=1)
        runs.append(traj)
    middle, edge = runs
    d = np.asarray(edge.x[:, 1] - edge.x[:, 0])
    d -= BOX * np.round(d / BOX)
    in_contact = np.linalg.norm(d, axis=1) < 2 * R
    straddles = np.abs(np.asarray(edge.x[:, 1, 0] - edge.x[:, 0, 0])) > 3  # the two are on opposite sides
    assert np.any(in_contact & straddles)  # the contact really spans the edge for a while
    assert in_contact.sum() > 30 and not in_contact[-1]  # a whole contact, over by the end
    np.testing.assert_allclose(np.asarray(edge.v), np.asarray(middle.v), rtol=0, atol=1e-11)
    np.testing.assert_allclose(np.asarray(edge.omega), np.asarray(middle.omega), rtol=0, atol=1e-11)


# ---- repeated neighbour-list overflow -------------------------------------------------------


def test_clustering_overflows_the_list_several_times_and_loses_no_contact(monkeypatch):
    rng = np.random.default_rng(2)
    g = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = 1.6 * g + rng.uniform(-0.05, 0.05, g.shape)
    v = -1.5 * (x - x.mean(0))  # a loose cube collapsing onto its centre at t = 2/3 (1500 steps)
    n = len(x)
    params = jaxrot.ContactParams(k_n=1e4, gamma_n=20.0, gamma_t=2.0, mu=0.3)
    dt = float(jaxrot.contact_duration(params, 1.0, 1.0)) / 50
    # a wide skin (reach 3 radii) makes each sphere's neighbour count climb from 0 to dozens
    tight = jaxrot.Scene(np.full(n, R), np.ones(n), dt=dt, capacity_multiplier=1.0, skin=1.0)
    roomy = jaxrot.Scene(np.full(n, R), np.ones(n), dt=dt, capacity_multiplier=1.0, skin=1.0)

    growths = []
    grow = jaxrot.simulate.grow_neighbors
    monkeypatch.setattr(jaxrot.simulate, "grow_neighbors", lambda *a, **kw: growths.append(a[2]) or grow(*a, **kw))
    start = tight.init(x, v, params=params)
    end, traj = jaxrot.run(tight, start, params, 2000, record_every=10, chunk_steps=100)
    assert len(growths) >= 3, growths  # it overflowed, grew, and overflowed again, several times in one run

    big = roomy.init(x, v, params=params)
    big = grow(roomy, big, n - 1 - big.neighbors.idx.shape[1])  # room for every pair from the start
    ref_end, ref = jaxrot.run(roomy, big, params, 2000, record_every=10, chunk_steps=2000)

    def touching(t):
        d = np.linalg.norm(np.asarray(t.x)[:, :, None] - np.asarray(t.x)[:, None, :], axis=-1)
        return (d < 2 * R).sum(axis=(1, 2)) - n

    np.testing.assert_array_equal(touching(traj), touching(ref))  # the same contacts, frame by frame
    assert touching(ref).max() > 2 * n  # it did clump
    np.testing.assert_allclose(np.asarray(end.x), np.asarray(ref_end.x), rtol=0, atol=1e-11)
