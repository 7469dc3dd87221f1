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
    (damped) at the zero-load overlap delta(a_0) (closed form to 1e-12); pulled apart at a constant speed
    the neck holds past touching and breaks within one step's travel of delta = -d_po."""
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
    """d (final separation) / d cohesion, E and damp through 2000 steps of a damped neck that keeps its contact:
    reverse mode against converged central differences (h = 1e-5 and 1e-6 relative agree), finite everywhere."""
    scene = pair()
    start = scene.init(np.array([[0, 0, 0], [2 * R - 1e-3, 0, 0]]), np.array([[0.02, 0, 0], [-0.02, 0, 0]]),
                       params=PARAMS)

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
