"""JKR cohesion (`pair granular` normal `jkr`, `jaxrot.laws.granular`) against its closed forms.

JKR in LAMMPS' form: E* = E / (2 (1 - nu^2)), gamma = cohesion, the contact radius a solves
delta = a^2 / R - 2 sqrt(pi gamma a / E*), F_ne = (4/3) E* a^3 / R - 4 sqrt(pi gamma E*) a^(3/2):
zero load at a_0^3 = 9 pi gamma R^2 / E*, the least force -3 pi gamma R (the pull-off force under
load control), a neck that forms at touching and breaks at delta = -d_po, d_po = cbrt(3 pi^2 / 16)
(R gamma^2 / E*^2)^(1/3). (Against LAMMPS itself: benchmarks/results/lammps_laws.md.)
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import laws

R, M = 0.5, 1.0
TEXT = "jkr 1e5 {damp} 0.3 2.0 tangential mindlin NULL 0.5 0.5 damping mass_velocity"
LAW, PARAMS = laws.from_lammps(TEXT.format(damp=5.0))
E_STAR = PARAMS.E / (2 * (1 - PARAMS.nu**2))
GAMMA = PARAMS.cohesion


def pulloff_distance(r_eff):
    return (3 * math.pi**2 / 16) ** (1 / 3) * (r_eff * GAMMA**2 / E_STAR**2) ** (1 / 3)


def overlap_at(a, r_eff):
    return a * a / r_eff - 2 * math.sqrt(math.pi * GAMMA * a / E_STAR)


def pair(params=PARAMS, dt_fraction=50):
    t_c = LAW.contact_duration(params, M, M, R, R)
    return jaxrot.Scene([R, R], [M, M], dt=t_c / dt_fraction, law=LAW, orientation=None)


def separations(scene, state, params, n):
    """(overlap, in contact) after each of n steps, for the pair (sphere 0's slot of sphere 1)."""
    step = jaxrot.make_step(scene)

    def one(s, _):
        s = step(s, params)
        overlap = 2 * R - jnp.linalg.norm(s.x[1] - s.x[0])
        return s, (overlap, jnp.max(s.history[0]["touch"]))

    end, (overlap, touch) = jax.lax.scan(one, state, None, length=n)
    return end, np.asarray(overlap), np.asarray(touch)


def test_a_pair_touches_settles_at_zero_load_and_its_neck_breaks_at_the_pull_off_distance():
    """Two spheres coming together slowly feel nothing until they touch, then snap into a neck that settles
    (damped) at the zero-load overlap delta(a_0) (closed form to 1e-12); set moving apart at 0.2 each,
    undamped, the neck holds past touching and breaks within one step's travel of delta = -d_po."""
    scene = pair()
    r_eff = R / 2
    start = scene.init(np.array([[0, 0, 0], [2 * R + 1e-4, 0, 0]]), np.array([[0.01, 0, 0], [-0.01, 0, 0]]),
                       params=PARAMS)
    end, overlap, touch = separations(scene, start, PARAMS, 20000)
    first = int(np.argmax(touch > 0))
    assert first > 0 and overlap[first] > 0 >= overlap[first - 1]  # no force before touching: it forms at overlap 0
    a0 = (9 * math.pi * GAMMA * r_eff**2 / E_STAR) ** (1 / 3)
    assert abs(overlap[-1] - overlap_at(a0, r_eff)) < 1e-12 * overlap_at(a0, r_eff) + 1e-15  # measured 3e-17
    # pull it apart: each sphere at 0.2 away from the other (and no damping: the neck's own force decides)
    undamped = dataclasses.replace(PARAMS, damp=0.0)
    apart = end.replace(v=jnp.array([[-0.2, 0, 0], [0.2, 0, 0]]))
    _, overlap, touch = separations(scene, apart, undamped, 4000)
    last = int(np.argmin(touch > 0)) - 1  # the last step in contact
    assert last > 0 and overlap[last] < 0  # held past touching
    travel = abs(overlap[last + 1] - overlap[last])
    assert -pulloff_distance(r_eff) <= overlap[last] < -pulloff_distance(r_eff) + travel
    assert overlap[last + 1] < -pulloff_distance(r_eff)


def collide_head_on(params, dt_fraction, n_contact_times=15):
    """Two spheres at 0.2 each head on, from 1e-3 apart: per step (kinetic, elastic, in contact, overlap)."""
    scene = pair(params, dt_fraction=dt_fraction)
    start = scene.init(np.array([[0, 0, 0], [2 * R + 1e-3, 0, 0]]), np.array([[0.2, 0, 0], [-0.2, 0, 0]]),
                       params=params)
    step = jaxrot.make_step(scene)

    def one(s, _):
        s = step(s, params)
        e = jaxrot.energy(scene, s, params)
        return s, (e["kinetic"], e["elastic"], jnp.max(s.history[0]["touch"]),
                   2 * R - jnp.linalg.norm(s.x[1] - s.x[0]))

    _, out = jax.lax.scan(one, start, None, length=n_contact_times * dt_fraction)
    return map(np.asarray, out)


def test_an_undamped_collision_keeps_its_energy_while_touching_and_loses_the_neck_s_at_the_break():
    """Undamped and frictionless, head on: kinetic + elastic energy (`jaxrot.energy`, the law's integral of
    F_ne from touching) is constant while the neck holds, to velocity Verlet's O(dt^2); the force jumps at
    touching (to -(8/3) pi gamma R) and at the break (from -3 pi gamma R), so entering and leaving cost at
    most that force times a step's travel; and the energy the spheres lose at the break is the neck's closed
    form U(a_po) - U(a_touch), with U(a) = (8/15) E* a^5 / R^2 - (8/3) sqrt(pi gamma E*) a^(7/2) / R +
    2 pi gamma a^2."""
    params = dataclasses.replace(PARAMS, damp=0.0, mu=0.0)
    r = R / 2
    k0 = 0.5 * 2 * M * 0.2**2

    def u(a):
        return (8 / 15 * E_STAR * a**5 / r**2 - 8 / 3 * math.sqrt(math.pi * GAMMA * E_STAR) * a**3.5 / r
                + 2 * math.pi * GAMMA * a**2)

    a_touch = (4 * math.pi * GAMMA * r**2 / E_STAR) ** (1 / 3)  # delta(a) = 0
    a_po = (9 * math.pi * GAMMA * r**2 / (4 * E_STAR)) ** (1 / 3)  # dF/da = 0: F = -3 pi gamma R, the break
    assert abs(overlap_at(a_po, r) + float(LAW.pulloff_distance(PARAMS, r))) < 1e-12 * pulloff_distance(r)
    neck = u(a_po) - u(a_touch)  # 0.096 k0
    variation = {}
    for fraction in (100, 200):
        kinetic, elastic, touch, overlap = collide_head_on(params, fraction)
        inside = np.flatnonzero(touch > 0)
        assert inside.size > 0 and inside[0] > 0 and touch[-1] == 0 and elastic[-1] == 0  # touched, came apart
        first, last = inside[0], inside[-1]
        total = kinetic[inside] + elastic[inside]
        variation[fraction] = np.ptp(total) / k0
        entering = abs(overlap[first] - overlap[first - 1])
        # measured 0.3 (t_c/100) and 0.1 (t_c/200) of the bound
        assert abs(total[0] - k0) <= 8 / 3 * math.pi * GAMMA * r * entering
        leaving = abs(overlap[last + 1] - overlap[last])
        assert abs(total[-1] - kinetic[-1] - neck) <= 3 * math.pi * GAMMA * r * leaving  # measured 0.21, 0.24
        # and from the velocities alone: what the spheres leave with is what they came with less the neck's
        # closed form, within the two jumps' bounds
        assert abs(k0 - kinetic[-1] - neck) <= math.pi * GAMMA * r * (8 / 3 * entering + 3 * leaving)
    # second order: halving dt divides the variation by 4 (measured 2.3e-4 at t_c/100, 5.7e-5 at t_c/200)
    assert variation[200] < 1e-4 and variation[100] / variation[200] > 3.5, variation


@pytest.mark.parametrize("load", [0.95, 1.05])
def test_a_sphere_hangs_from_a_ceiling_below_the_pull_off_force_and_falls_above(load):
    """A sphere under a ceiling (a plane facing down) with gravity pulling it off: JKR's least force is
    -3 pi gamma R, so it hangs at 0.95 of that weight (started at that load's equilibrium on the stable branch,
    it stays there) and falls at 1.05."""
    r_eff = R  # a sphere against a flat wall
    f_po = 3 * math.pi * GAMMA * r_eff
    g = load * f_po / M
    ceiling = jaxrot.Plane((0, 0, 0), (0, 0, -1))
    t_c = LAW.contact_duration(PARAMS, M, math.inf, R)
    scene = jaxrot.Scene([R], [M], walls=[ceiling], gravity=(0, 0, -g), dt=t_c / 50, law=LAW, orientation=None)

    def force(a):
        return 4 / 3 * E_STAR * a**3 / r_eff - 4 * math.sqrt(math.pi * GAMMA * E_STAR) * a**1.5

    a_min = (1.5 * r_eff * math.sqrt(math.pi * GAMMA / E_STAR)) ** (2 / 3)  # the least force's contact radius
    assert force(a_min) == pytest.approx(-f_po, rel=1e-12)
    target = -min(load, 0.999) * f_po  # the stable branch (a > a_min) at this load, by bisection
    lo, hi = a_min, 10 * a_min
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if force(mid) < target else (lo, mid)
    delta = overlap_at(lo, r_eff)
    start = scene.init(np.array([[0, 0, -R + delta]]), params=PARAMS)
    start = start.replace(history=(start.history[0], {**start.history[1], "touch": jnp.ones((1, 1))}))
    end = jaxrot.run(scene, start, PARAMS, 20000)
    if load < 1:
        assert abs(float(end.x[0, 2]) - float(start.x[0, 2])) < 1e-9 and float(end.history[1]["touch"][0, 0]) == 1
    else:
        assert float(end.x[0, 2]) < -R - 0.01 and float(end.history[1]["touch"][0, 0]) == 0


def test_gradients_through_a_held_neck_equal_finite_differences():
    """d (final separation) / d cohesion, E and damp through 2000 steps of a damped neck that starts stretched
    past touching (overlap -d_po / 2, held) and pulls itself in, keeping its contact: reverse mode against
    converged central differences (h = 1e-5 and 1e-6 relative agree), finite everywhere."""
    scene = pair()
    stretched = -0.5 * pulloff_distance(R / 2)
    start = scene.init(np.array([[0, 0, 0], [2 * R - stretched, 0, 0]]), params=PARAMS)
    held = {**start.history[0], "touch": jnp.where(start.neighbors.idx < 2, 1.0, 0.0)}
    start = jaxrot.initial.with_forces(scene, start.replace(history=(held, start.history[1])), PARAMS)
    _, overlap, touch = separations(scene, start, PARAMS, 2000)
    assert overlap[0] < 0 and overlap.max() > 0 and touch.min() == 1  # past touching, then pressed; never open

    @jax.jit
    def gap(p):
        end = jaxrot.rollout(scene, start, p, 2000)
        return jnp.linalg.norm(end.x[1] - end.x[0])

    g = jax.jit(jax.grad(gap))(PARAMS)  # measured: AD = fd(h = 1e-6) to 1e-7 (cohesion), 4e-7 (E), 2e-6 (damp)
    for name in ("cohesion", "E", "damp"):
        base = float(getattr(PARAMS, name))
        at = lambda value: float(gap(dataclasses.replace(PARAMS, **{name: value})))  # noqa: E731
        fd = [(at(base * (1 + h)) - at(base * (1 - h))) / (2 * h * base) for h in (1e-5, 1e-6)]
        assert abs(fd[0] - fd[1]) < 1e-4 * abs(fd[1]), (name, fd)
        assert np.isfinite(float(getattr(g, name)))
        np.testing.assert_allclose(float(getattr(g, name)), fd[1], rtol=1e-4, err_msg=name)
    assert all(np.isfinite(float(v)) for v in jax.tree_util.tree_leaves(g))


def test_refusals():
    for text, message in [
        ("jkr 1e5 0.5 0.3 2.0 tangential mindlin NULL 0.5 0.5 damping tsuji", "tsuji damping cannot be used with "
                                                                               "the cohesive jkr"),
        ("jkr 1e5 5 0.3 2.0 tangential mindlin NULL 0.5 0.5 limit_damping", "limit_damping cannot be used with "
                                                                            "the cohesive jkr"),
    ]:
        with pytest.raises(ValueError, match=message):
            laws.from_lammps(text)
    # a neck that could reach beyond what the neighbour lists hold: the skin must cover its pull-off distance
    sticky = dataclasses.replace(PARAMS, cohesion=2000.0)
    scene = jaxrot.Scene([R, R], [M, M], dt=1e-4, law=LAW, orientation=None, skin=0.01)
    with pytest.raises(ValueError, match=r"more than half the skin \(0.01\).*Give Scene\(skin=\.\.\.\) >= "):
        scene.init(np.array([[0, 0, 0], [1.5, 0, 0]]), params=sticky)
    # inside a concave wall the effective radius, and so the reach, is larger than the sphere's
    # in a cylinder of radius 1 (curvature radius -2), R_eff = R / (1 - R / 2) = 0.667; the skin covers R's reach
    tube = jaxrot.Cylinder((0, 0, 0), (0, 0, 1), 1.0, inside=True)
    scene = jaxrot.Scene([R], [M], dt=1e-4, law=LAW, orientation=None, skin=2.1 * LAW.reach(PARAMS, R),
                         walls=[tube])
    with pytest.raises(ValueError, match="largest effective radius, 0.6667"):
        scene.init(np.array([[0, 0, 0]]), params=PARAMS)
    # walls whose contacts move between columns do not carry a neck: refused
    for wall in (jaxrot.walls.Revolution((0, 0, 0), (0, 0, 1), [(-1.0, 2.0), (0.0, 2.5), (1.0, 2.0)]),):
        with pytest.raises(ValueError, match="is not carried across them. Use Plane, Cylinder or SphereWall"):
            jaxrot.Scene([R], [M], dt=1e-4, law=LAW, walls=[wall])


def test_no_cohesion_is_hertz_with_finite_gradients():
    """cohesion = 0 (e.g. a species pair with one cohesionless material) is hertz/material: undamped (with
    damping JKR's Coulomb limit takes the elastic force, as LAMMPS', Hertz's the total), an oblique collision
    runs the same to roundoff; and damped, the gradients with respect to every parameter are finite
    (d/d cohesion is taken as 0 there, where the one-sided derivative is infinite)."""
    jkr, params = laws.from_lammps("jkr 1e5 0 0.3 0.0 tangential mindlin NULL 0.5 0.5 damping mass_velocity")
    hertz, hertz_params = laws.from_lammps("hertz/material 1e5 0 0.3 tangential mindlin NULL 0.5 0.5 "
                                           "damping mass_velocity")
    x, v = np.array([[0, 0, 0], [2 * R + 1e-3, 0, 0]]), np.array([[0.1, 0.02, 0], [-0.1, 0, 0]])
    t_c = hertz.contact_duration(hertz_params, M, M, R, R)
    ends = []
    for law, p in ((jkr, params), (hertz, hertz_params)):
        scene = jaxrot.Scene([R, R], [M, M], dt=t_c / 50, law=law)
        start = scene.init(x, v, params=p)
        ends.append(jaxrot.rollout(scene, start, p, 300))
    np.testing.assert_allclose(np.asarray(ends[0].v), np.asarray(ends[1].v), rtol=0, atol=1e-13)
    assert float(ends[0].v[1, 0]) > 0  # they collided and parted

    params = dataclasses.replace(params, damp=5.0)
    scene = jaxrot.Scene([R, R], [M, M], dt=t_c / 50, law=jkr)
    start = scene.init(x, v, params=params)
    g = jax.grad(lambda p: jnp.sum(jaxrot.rollout(scene, start, p, 300).v[:, 0] ** 2))(params)
    assert all(np.isfinite(float(leaf)) for leaf in jax.tree_util.tree_leaves(g)), g


def test_float32_holds_micron_grains():
    """Glass-like grains of radius 1e-5 m (E = 7e10 Pa, gamma = 0.05 J/m^2) pressed to 1e-3 of their radius:
    the pair force in float32 equals float64's to 1e-4 (measured 1.6e-5: float32's spacing of positions 2e-5
    apart holds their overlap of 2e-8 to about 6e-5). The law works in JKR's own units: LAMMPS' form builds
    (delta R)^3 ~ 1e-39, which XLA flushes to zero in float32."""
    law, params = laws.from_lammps("jkr 7e10 0 0.25 0.05 tangential mindlin NULL 0.5 0.5 damping mass_velocity")
    r, m = 1e-5, 2500 * 4 / 3 * math.pi * 1e-15
    forces = {}
    for dtype in (np.float32, np.float64):
        scene = jaxrot.Scene([r, r], [m, m], dt=1e-9, law=law, orientation=None, skin=1e-6)
        x = np.array([[0, 0, 0], [2 * r * (1 - 1e-3), 0, 0]], dtype)
        forces[dtype] = float(scene.init(x, params=params).force[1, 0])
    assert forces[np.float64] > 0  # pressed: repelled
    assert abs(forces[np.float32] / forces[np.float64] - 1) < 1e-4, forces


def test_a_sphere_taken_out_keeps_no_neck():
    """A sphere held to a floor by its neck (stretched past touching), inside an outlet: once taken out it
    feels nothing (its neck is not held for a sphere that is not active), and its contact history is
    cleared."""
    floor = jaxrot.Plane((0, 0, 0), (0, 0, 1))
    t_c = LAW.contact_duration(PARAMS, M, math.inf, R)
    outlet = jaxrot.pool.Outlet(([-1, -1, -1], [1, 1, 1]))
    scene = jaxrot.Scene([R, R], [M, M], walls=[floor], dt=t_c / 50, law=LAW, orientation=None, outlets=[outlet])
    x = np.array([[0, 0, R + 0.5 * pulloff_distance(R)], [5.0, 0, 2 * R]])  # sphere 1: away from both
    start = scene.init(x, params=PARAMS)
    walls = {**start.history[1], "touch": start.history[1]["touch"].at[0, 0].set(1.0)}
    start = jaxrot.initial.with_forces(scene, start.replace(history=(start.history[0], walls)), PARAMS)
    assert float(start.force[0, 2]) < 0  # the neck pulls it down
    end = jaxrot.run(scene, start, PARAMS, 50)
    assert not bool(jaxrot.pool.active_of(end)[0]) and bool(jaxrot.pool.active_of(end)[1])
    assert float(jnp.abs(end.force[0]).max()) == 0 and float(end.history[1]["touch"][0, 0]) == 0
