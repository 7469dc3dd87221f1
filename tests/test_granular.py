"""LAMMPS' pair granular (`jaxrot.laws.granular`) against closed forms: Hertz, rolling resistance, gradients.

(Against LAMMPS itself, every sub-model: benchmarks/peer/compare_laws.py, benchmarks/results/lammps_laws.md.)
"""

import dataclasses
import math

import jax
import numpy as np
import pytest

import jaxrot
from jaxrot import laws
from helpers import scene_file


def test_from_lammps_reads_a_pair_granular_coefficient_text():
    law, p = laws.from_lammps("hertz/material 1e5 0.3 0.3 tangential mindlin NULL 1.0 0.5 damping tsuji "
                              "rolling sds 500 20 0.1 twisting marshall")
    assert law == laws.Granular("hertz/material", "tsuji", "mindlin", kt_from_material=True, rolling="sds",
                                twisting="marshall")
    assert (p.E, p.damp, p.nu, p.xt, p.mu, p.k_roll, p.gamma_roll, p.mu_roll) == (1e5, 0.3, 0.3, 1, 0.5, 500, 20, 0.1)
    # NULL kt is LAMMPS' 8 G*, G* = E / (4 (2 - nu) (1 + nu)); damping defaults to viscoelastic
    assert float(law.tangential_stiffness(p)) == pytest.approx(8 * 1e5 / (4 * 1.7 * 1.3), rel=1e-15)
    law, p = laws.from_lammps("hooke 1e4 5 tangential linear_history 2e3 0.5 0.4 limit_damping")
    assert (law.damping, law.limit_damping, p.kn, p.kt) == ("viscoelastic", True, 1e4, 2e3)
    for text, message in [
        ("hooke 1e4 5", "needs a tangential model"),
        ("mdr 1e5 0.3 1 1 1 1 tangential mindlin NULL 1 0.5", "mdr is not implemented"),
        ("hooke 1e4 5 tangential linear_history 2e3 0.5", "takes 3 coefficients"),
        ("hooke 1e4 x tangential linear_nohistory 0.5 0.5", "coefficient 2 of hooke = 'x'"),
        ("hooke 1e4 5 tangential linear_history NULL 0.5 0.5", "coefficient 1 of linear_history = 'NULL'"),
        ("hooke 1e4 5 tangential linear_nohistory 0.5 0.5 damping foo", "damping 'foo'"),
        ("hooke 1e4 5 tangential linear_nohistory 0.5 0.5 heat area 1", "'heat' is not a pair granular keyword"),
        ("hooke 1e4 5 tangential mindlin NULL 0.5 0.5", "kt_from_material needs"),
        ("hertz/material 1e5 2 0.3 tangential mindlin NULL 1 0.5 damping tsuji", "the coefficient of restitution"),
    ]:
        with pytest.raises(ValueError, match=message):
            laws.from_lammps(text)
    # a coefficient the options do not use is refused, not silently dropped
    with pytest.raises(ValueError, match=r"sets \['k_roll'\], which the law"):
        law.check_params(dataclasses.replace(p, k_roll=5.0))


def _hertz_impact(steps):
    """Two equal spheres of hertz/material meet head-on at relative speed v, undamped: duration
    2.87 (m*^2 / (R* E*^2 v))^(1/5) (exactly 2 sqrt(pi) G(7/5) / G(9/10) d / v) and largest overlap
    d = (15 m* v^2 / (16 E* sqrt(R*)))^(2/5), E* = E / (2 (1 - nu^2)) (Hertz; Johnson 1985)."""
    law, params = laws.from_lammps("hertz/material 1e6 0 0.3 tangential mindlin NULL 0 0.5")
    radius, m, v = 0.5, 1.0, 1.0
    m_eff, r_eff, e_star = m / 2, radius / 2, 1e6 / (2 * (1 - 0.3**2))
    overlap = (15 * m_eff * v**2 / (16 * e_star * math.sqrt(r_eff))) ** 0.4
    t_c = 2 * math.sqrt(math.pi) * math.gamma(1.4) / math.gamma(0.9) * overlap / v
    assert t_c == pytest.approx(2.87 * (m_eff**2 / (r_eff * e_star**2 * v)) ** 0.2, rel=1e-3)
    scene = jaxrot.Scene([radius] * 2, [m] * 2, dt=t_c / steps, law=law, damping_velocity="half_step",
                         orientation=None)
    state = scene.init(np.array([[0.0, 0, 0], [2 * radius, 0, 0]]), np.array([[v / 2, 0, 0], [-v / 2, 0, 0]]),
                       params=params)
    _, frames = jaxrot.rollout(scene, state, params, int(1.5 * steps), record_every=1)
    depth = 2 * radius - (np.asarray(frames.x)[:, 1, 0] - np.asarray(frames.x)[:, 0, 0])
    k = np.flatnonzero(depth > 0)[-1]  # the contact ends between frames k and k + 1: interpolate
    end = (k + 1 + depth[k] / (depth[k] - depth[k + 1])) * scene.dt
    return abs(end / t_c - 1), abs(depth.max() / overlap - 1)


def test_a_users_jitted_scan_with_the_parameters_closed_over_traces():
    """The pure path under a user's own jit with the parameters closed over (concrete values inside the
    trace): the law's checks read them on the host, so the scan traces (it failed in the checks of which
    coefficients are in use: a jnp comparison there is traced under the outer jit). Traced, not compiled:
    the failure was at trace time."""
    law, params = laws.from_lammps("hertz/material 1e6 0.3 0.3 tangential mindlin NULL 1.0 0.5 damping tsuji")
    scene = jaxrot.Scene([0.5] * 2, [1.0] * 2, dt=1e-4, law=law)
    state = scene.init(np.array([[0.0, 0, 0], [0.999, 0, 0]]), params=params)
    step = jaxrot.make_step(scene)
    for closed in (params, params.astype(np.float64)):  # Python numbers, and jax arrays (Params.astype)
        jaxpr = jax.make_jaxpr(lambda s: jax.lax.scan(lambda s, _: (step(s, closed), None), s, None, length=5)[0])(state)
        assert "scan" in str(jaxpr)
    bad = dataclasses.replace(params, kn=jax.numpy.asarray(1.0))  # a coefficient hertz/material does not use
    with pytest.raises(ValueError, match="does not use"):
        jax.make_jaxpr(lambda s: step(s, bad))(state)


def test_hertz_material_impact_duration_and_overlap():
    (t_coarse, d_coarse), (t_fine, d_fine) = _hertz_impact(50), _hertz_impact(200)
    # measured: duration 2.1e-4 and 1.3e-5, overlap 2.0e-4 and 1.2e-5 at t_c/50 and t_c/200 (second
    # order in dt); the criterion of the literature is 0.5 %
    assert max(t_coarse, d_coarse) < 5e-3, (t_coarse, d_coarse)
    assert t_fine < t_coarse / 10 and d_fine < d_coarse / 10, (t_coarse, t_fine, d_coarse, d_fine)


# A sphere on a floor under gravity tilted by theta, with sticking Mindlin friction (mu = 0.8) and
# rolling resistance (sds, mu_roll = 0.1): at rest the rolling torque R |F_r| must balance the
# friction's m g sin(theta) R, so the sphere holds while tan(theta) <= mu_roll and rolls above it,
# at a = 5/7 g (sin(theta) - mu_roll cos(theta)) once the rolling spring is at its cap.
MU_ROLL, G, R, M = 0.1, 10.0, 0.5, 1.0
INCLINE = ("hertz/material 1e5 0.5 0.3 tangential mindlin NULL 1.0 0.8 damping tsuji "
           f"rolling sds 1e3 40 {MU_ROLL}")
INCLINE_DT, SETTLE, MEASURE = 1e-3, 1500, 1000


def _incline(theta):
    law, params = laws.from_lammps(INCLINE)
    scene = jaxrot.Scene([R], [M], walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))],
                         gravity=(G * math.sin(theta), 0, -G * math.cos(theta)), dt=INCLINE_DT, law=law,
                         orientation=None)
    # start at the overlap that carries the weight: F = (4/3) E* sqrt(R d) d
    k = float(law.stiffness(params))
    rest = (M * G * math.cos(theta) / (k * math.sqrt(R))) ** (2 / 3)
    state = scene.init(np.array([[0.0, 0.0, R - rest]]), np.zeros((1, 3)), params=params)
    return scene, state, params


@pytest.fixture(scope="module")
def holding():
    scene, state, params = _incline(0.7 * math.atan(MU_ROLL))
    settled = jaxrot.run(scene, state, params, n_steps=SETTLE)
    final = jaxrot.run(scene, settled, params, n_steps=MEASURE)
    return scene, state, params, settled, final


def test_rolling_resistance_holds_a_sphere_below_its_angle(holding):
    _, _, _, settled, final = holding
    drift = np.abs(np.asarray(final.x - settled.x)).max() / R
    # measured: 2.2e-11 R over the last 1000 steps, speed 5.5e-15 (after a give of 1.8e-3 R while the
    # springs load); margins ~50x and ~200x
    assert drift < 1e-9 and np.abs(np.asarray(final.v)).max() < 1e-12, (drift, np.asarray(final.v))


def test_rolling_resistance_lets_a_sphere_roll_above_its_angle():
    theta = 1.3 * math.atan(MU_ROLL)
    scene, state, params = _incline(theta)
    start = jaxrot.run(scene, state, params, n_steps=SETTLE)
    end = jaxrot.run(scene, start, params, n_steps=MEASURE)
    a = float(end.v[0, 0] - start.v[0, 0]) / (MEASURE * INCLINE_DT)
    exact = 5 / 7 * G * (math.sin(theta) - MU_ROLL * math.cos(theta))
    # measured: 2.3e-13 relative (the rolling force sits at its cap: no error from dt)
    assert abs(a / exact - 1) < 1e-10, (a, exact)
    # it rolls (surface speed ~ 0), not slides
    slip = float(end.v[0, 0] - R * end.omega[0, 1])
    assert abs(slip) < 1e-3 * float(end.v[0, 0]), slip


def test_gradients_at_rest_are_finite_and_equal_finite_differences(holding):
    """At rest from the start (zero slip, zero spin), d x / d params is NaN-free, and d x / d k_roll (the
    rolling spring's static give, smooth while it holds) equals a central finite difference."""
    scene, state, params, _, _ = holding

    def x_final(p):
        return jaxrot.rollout(scene, state, p, 300).x[0, 0]

    g = jax.grad(x_final)(params)
    for name in laws.param_names(params):
        assert np.isfinite(float(getattr(g, name))), name
    h = 1e-3 * params.k_roll
    fd = (x_final(dataclasses.replace(params, k_roll=params.k_roll + h))
          - x_final(dataclasses.replace(params, k_roll=params.k_roll - h))) / (2 * h)
    assert abs(float(fd)) > 0 and abs(float(g.k_roll - fd)) < 1e-5 * abs(float(fd)), (g.k_roll, fd)


def test_a_scene_file_gives_the_law_as_lammps_text(tmp_path):
    from jaxrot import config

    text = scene_file('lammps = "hertz/material 1e6 0.5 0.3 tangential mindlin NULL 1.0 0.5 damping tsuji '
                      'rolling sds 500 20 0.1"')
    path = tmp_path / "scene.toml"
    path.write_text(text)
    scene, _, _, params = config.build(config.load(path), tmp_path, path)
    assert scene.law == laws.Granular("hertz/material", "tsuji", "mindlin", kt_from_material=True, rolling="sds")
    assert (params.E, params.mu_roll) == (1e6, 0.1)
    path.write_text(text.replace("damping tsuji", "damping soft"))
    with pytest.raises(ValueError, match=r"'contact.lammps': .* damping 'soft'; choose one of"):
        config.build(config.load(path), tmp_path, path)
    path.write_text(text.replace("[contact]", '[contact]\nlaw = "granular"'))
    with pytest.raises(config.ConfigError, match="gives both 'law' and 'lammps'"):
        config.load(path)
    path.write_text(text.replace("[contact]", "[contact]\nmu = 0.5"))
    with pytest.raises(config.ConfigError, match=r"unknown key 'contact.mu' in \[contact\]; allowed keys: lammps"):
        config.load(path)


# Three spheres in a vertical plane: two on a floor with a gap of R/20, one on top. Sticking friction holds
# them while mu >= tan(alpha/2) at every contact, alpha the angle of the upper contacts from the vertical
# (sin(alpha) = (R + gap/2) / 2R: tan(alpha/2) = 0.2757, about 2 - sqrt(3)); below it the bottom ones roll
# and slide apart.
STACK = "hertz/material 1e6 0.5 0.3 tangential mindlin NULL 1.0 {mu} damping tsuji"


def _stack(law, params, weight_overlap):
    xb = R + 0.025 * R
    low = R - weight_overlap
    x = np.array([[-xb, 0, low], [xb, 0, low], [0, 0, low + math.sqrt((2 * R) ** 2 - xb**2)]])
    t_c = law.contact_duration(params, M, M, R, R)
    scene = jaxrot.Scene([R] * 3, [M] * 3, walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], gravity=(0, 0, -G),
                         dt=t_c / 50, law=law, orientation=None)
    return scene, scene.init(x, params=params), t_c


def _hertz_stack(mu):
    law, params = laws.from_lammps(STACK.format(mu=mu))
    # each bottom sphere carries 1.5 weights: (4/3) E* sqrt(R d) d = 1.5 m g
    return (*_stack(law, params, (1.5 * M * G / (float(law.stiffness(params)) * math.sqrt(R))) ** (2 / 3)), params)


def _spread(scene, state, params, settle, measure):
    settled = jaxrot.run(scene, state, params, n_steps=settle)
    final = jaxrot.run(scene, settled, params, n_steps=measure)
    return np.abs(np.asarray(final.x - settled.x)).max() / R


@pytest.mark.parametrize("durations", [1000, pytest.param(10000, marks=pytest.mark.slow)])
def test_static_friction_holds_three_spheres_above_the_critical_mu_and_not_below(durations):
    angle = math.asin((R + 0.025 * R) / (2 * R))
    assert math.tan(angle / 2) == pytest.approx(0.2757, abs=1e-4)
    scene, state, t_c, params = _hertz_stack(0.5)
    for mu, holds in ((0.5, True), (0.3, True), (0.25, False)):  # the same compiled scene: mu is a parameter
        p = dataclasses.replace(params, mu=mu)
        drift = _spread(scene, scene.init(np.asarray(state.x), params=p), p, 400 * 50, durations * 50)
        # measured: 0 (positions unchanged to the last bit) at mu = 0.5 and 0.3 over 1000 t_c; 17 R at 0.25
        assert (drift < 1e-6) if holds else (drift > 0.1), (mu, drift)


def test_the_lecture_s_viscous_friction_lets_the_stack_creep():
    """The lecture's Haff-Werner friction has no spring: below the Coulomb cap the tangential force is
    gamma_t v_s, which vanishes at rest, so the stack that a history law holds creeps apart."""
    params = jaxrot.params_from_restitution(0.5, 0.01, M, M, gamma_t=5.0, mu=0.5)
    scene, state, t_c = _stack(jaxrot.SpringDashpotHaffWerner(), params, 1.5 * M * G / params.k_n)
    drift = _spread(scene, state, params, 400 * 50, 1000 * 50)
    # measured: the bottom spheres move 7.3 R apart over 1000 contact durations (gamma_t = 5, mu = 0.5)
    assert drift > 1.0, drift


@pytest.mark.slow  # CI's budget (38 s): AD = FD of the laws at rest stays in CI (test_gradients_at_rest_...)
def test_gradients_while_sliding_and_while_rolling_equal_the_closed_forms():
    """Sliding: a sphere pushed along a floor without spin slides at dv/dt = -mu g until it rolls, so
    d v / d mu = -g t once the tangential spring has loaded to its cap. Rolling against rolling
    resistance down an incline: d v / d mu_roll = -5/7 g cos(theta) t. AD against both, and a finite
    difference; and calibrate fits the rolling friction by name."""
    law, params = laws.from_lammps("hertz/material 1e5 0.5 0.3 tangential mindlin NULL 1.0 0.3 damping tsuji")
    rest = (M * G / (float(law.stiffness(params)) * math.sqrt(R))) ** (2 / 3)
    dt, steps = 2e-4, 250  # 0.05, half the time to rolling, 2 v0 / (7 mu g) = 0.095
    floor = jaxrot.Scene([R], [M], walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], gravity=(0, 0, -G), dt=dt, law=law,
                         orientation=None)
    start = floor.init(np.array([[0.0, 0.0, R - rest]]), np.array([[1.0, 0.0, 0.0]]), params=params)

    def speed(mu):
        return jaxrot.rollout(floor, start, dataclasses.replace(params, mu=mu), steps).v[0, 0]

    g = float(jax.grad(speed)(params.mu))
    h = 1e-4
    fd = float(speed(params.mu + h) - speed(params.mu - h)) / (2 * h)
    # measured: AD = FD to 2.9e-11; the closed form within 2.0e-3, one step's worth of the 250 (the first
    # half-kick uses the state's stored force, and the first step's spring is loading)
    assert abs(g - fd) < 1e-8 * abs(fd) and g == pytest.approx(-G * steps * dt, rel=5e-3), (g, fd)

    theta = 1.3 * math.atan(MU_ROLL)
    scene, state, rolling = _incline(theta)
    settled = jaxrot.run(scene, state, rolling, n_steps=SETTLE)
    n = 500
    grad = jax.grad(lambda p: jaxrot.rollout(scene, settled, p, n).v[0, 0])(rolling)
    # n - 1/2 kicks: the first half-kick uses the state's stored force, computed before (no derivative)
    exact = -5 / 7 * G * math.cos(theta) * (n - 0.5) * INCLINE_DT
    # measured: within 1.3e-10 (the rolling force stays at its cap)
    assert float(grad.mu_roll) == pytest.approx(exact, rel=1e-8), (float(grad.mu_roll), exact)

    # calibrate fits the rolling friction by name, from a guess 30 % off, to the rolling speed it gave
    from jaxrot import calibrate

    observed = float(jaxrot.rollout(scene, settled, rolling, n).v[0, 0])
    loss = lambda p: (jaxrot.rollout(scene, settled, p, n).v[0, 0] - observed) ** 2  # noqa: E731
    result = calibrate.fit(loss, rolling, {"mu_roll": 0.7 * MU_ROLL}, max_iter=20)
    # measured: 1.1e-12 relative after 7 iterations
    assert result.params["mu_roll"] == pytest.approx(MU_ROLL, rel=1e-6), result.params


@pytest.mark.parametrize("rolling", ["epsd2", "constant"])
def test_the_angle_of_repose_resistances_hold_below_their_angle_and_roll_above(rolling):
    """Ai et al.'s models C (epsd2, an elastic-plastic spring) and A (a constant torque) on one incline
    (gravity tilted by theta = atan 0.1): sphere 0 with mu_roll = tan(theta) / 0.7 holds, sphere 1 with
    tan(theta) / 1.3 rolls at a = 5/7 g (sin(theta) - mu_roll cos(theta)); the two are species of one scene,
    far apart, on a floor of a third."""
    theta = math.atan(0.1)
    mus = [math.tan(theta) / 0.7, math.tan(theta) / 1.3]
    text = "hertz/material 1e5 0.5 0.3 tangential mindlin NULL 1.0 0.8 damping tsuji rolling {} {}"
    law, _ = laws.from_lammps(text.format(rolling, mus[0]))
    params = laws.from_lammps({(a, b): text.format(rolling, mus[a] if b == 2 > a else 0.0)
                               for a in range(3) for b in range(a, 3)})[1]
    scene = jaxrot.Scene([R, R], [M, M], walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1), species=2)],
                         gravity=(G * math.sin(theta), 0, -G * math.cos(theta)), dt=INCLINE_DT, law=law,
                         orientation=None, species=[0, 1])
    rest = (M * G * math.cos(theta) / (float(law.stiffness(laws.from_lammps(INCLINE)[1])) * math.sqrt(R))) ** (2 / 3)
    state = scene.init(np.array([[0.0, 0.0, R - rest], [0.0, 5.0, R - rest]]), np.zeros((2, 3)), params=params)
    start = jaxrot.run(scene, state, params, n_steps=SETTLE)
    end = jaxrot.run(scene, start, params, n_steps=MEASURE)
    a = float(end.v[1, 0] - start.v[1, 0]) / (MEASURE * INCLINE_DT)
    exact = 5 / 7 * G * (math.sin(theta) - mus[1] * math.cos(theta))
    held = abs(float(end.x[0, 0] - start.x[0, 0])) / R
    rolled = float(end.x[1, 0] - start.x[1, 0]) / R
    # measured: a within 5e-14 (at the cap, no error from dt); over the 1000 steps the held sphere moves
    # 1.8e-3 R (epsd2: its undamped spring rocks) or 5.7e-3 R (constant: the torque flips as the spin
    # does) and the rolling one 0.80 R or 0.67 R
    assert abs(a / exact - 1) < 1e-10, (a, exact)
    assert held < 1e-2 and rolled > 0.5, (held, rolled)


def test_oblique_impacts_in_gross_sliding_follow_coulomb_s_impulse():
    """An elastic Hertz-Mindlin sphere hits a wall at tan(theta) = v_t / v_n above 7/2 mu (1 + e): it slides
    throughout (Thornton et al. 2013, their large normalised angles), so the tangential impulse is mu times
    the normal one: v_t' = v_t - mu (1 + e) v_n and R omega' = 5/2 mu (1 + e) v_n, with e = 1 (undamped);
    head-on it rebounds at v_n without spin."""
    mu = 0.3
    law, params = laws.from_lammps(f"hertz/material 1e6 0 0.3 tangential mindlin NULL 0 {mu}")
    e_star = 1e6 / (2 * (1 - 0.3**2))
    overlap = (15 * M / (16 * e_star * math.sqrt(R))) ** 0.4  # a sphere on a wall at v_n = 1
    t_c = 2 * math.sqrt(math.pi) * math.gamma(1.4) / math.gamma(0.9) * overlap
    scene = jaxrot.Scene([R], [M], walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], dt=t_c / 200, law=law,
                         orientation=None, damping_velocity="half_step")
    for tan_theta in (0.0, 3.0, 6.0):
        state = scene.init(np.array([[0.0, 0.0, R + 1e-3]]), np.array([[tan_theta, 0.0, -1.0]]), params=params)
        end = jaxrot.run(scene, state, params, n_steps=300)
        v_t, v_n, spin = float(end.v[0, 0]), float(end.v[0, 2]), float(end.omega[0, 1]) * R
        sliding = tan_theta > 0
        # measured: within 3e-8 at t_c/200 (5.6e-10 at t_c/800: the scheme's error); margin ~30x
        assert v_n == pytest.approx(1.0, abs=1e-6), (tan_theta, v_n)
        assert v_t == pytest.approx(tan_theta - 2 * mu * sliding, abs=1e-6), (tan_theta, v_t)
        assert spin == pytest.approx(5 * mu * sliding, abs=1e-6), (tan_theta, spin)


def test_oblique_impacts_that_stick_reverse_the_contact_point_s_velocity():
    """The no-slip end of Thornton et al.'s oblique impacts (mu large), in closed form: an elastic Hertz
    sphere (m delta'' = -(4/3) E* a delta) with a Mindlin spring (m_t x'' = -kt a x, m_t = 2/7 m for the
    contact point of a solid sphere) whose kt = (2/7) (4/3) E* makes the two equations one, so x_t =
    (v_t / v_n) delta throughout: the sphere leaves with the contact point's tangential velocity reversed,
    v_t' = 3/7 v_t and R omega' = 10/7 v_t (angular momentum about the contact point kept). Started at
    touching (a contact that opens mid-step adds its first step's fraction to the spring: an O(dt) error),
    the error is the scheme's and shrinks at least as dt^2."""
    e_star = 1e6 / (2 * (1 - 0.3**2))
    law, params = laws.from_lammps(f"hertz/material 1e6 0 0.3 tangential mindlin {8 / 21 * e_star} 0 1000")
    overlap = (15 * M / (16 * e_star * math.sqrt(R))) ** 0.4  # a sphere on a wall at v_n = 1
    t_c = 2 * math.sqrt(math.pi) * math.gamma(1.4) / math.gamma(0.9) * overlap
    errors = {}
    for fraction in (100, 200):
        scene = jaxrot.Scene([R], [M], walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], dt=t_c / fraction, law=law,
                             orientation=None, damping_velocity="half_step")
        state = scene.init(np.array([[0.0, 0.0, R]]), np.array([[0.5, 0.0, -1.0]]), params=params)
        end = jaxrot.run(scene, state, params, n_steps=int(1.2 * fraction))
        assert float(end.x[0, 2]) > R  # it has left the wall
        v_t, v_n, spin = float(end.v[0, 0]), float(end.v[0, 2]), float(end.omega[0, 1]) * R
        errors[fraction] = max(abs(v_n - 1.0), abs(v_t - 3 / 7 * 0.5), abs(spin - 10 / 7 * 0.5))
    # measured 3.0e-7 at t_c/100, 2.6e-8 at t_c/200 (the normal rebound; the tangential 1.1e-7, 9.4e-9)
    assert errors[200] < 6e-8 and errors[100] / errors[200] > 4, errors


@pytest.mark.slow  # CI's budget (four compiles, ~20 s)
def test_a_smooth_cap_gives_a_sticking_contact_a_gradient_in_mu():
    """The three-sphere stack sticks at mu = 0.5: with LAMMPS' exact cap its motion does not depend on mu
    (d/dmu is exactly 0); with Granular(smoothing=eps) the caps are soft, d/dmu is finite and nonzero, and
    the motion stays within O(eps^2) of the exact law's."""
    law, params = laws.from_lammps(STACK.format(mu=0.5))
    smooth = dataclasses.replace(law, smoothing=0.05)
    weight = (1.5 * M * G / (float(law.stiffness(params)) * math.sqrt(R))) ** (2 / 3)
    out = {}
    for name, which in (("exact", law), ("smooth", smooth)):
        scene, state, _ = _stack(which, params, weight)
        state = jaxrot.run(scene, state, params, n_steps=400 * 50)  # settled: every contact sticks

        def x_final(mu, scene=scene, state=state):
            return jaxrot.rollout(scene, state, dataclasses.replace(params, mu=mu), 600).x[1, 0]

        out[name] = jax.value_and_grad(x_final)(params.mu)
    (x_exact, g_exact), (x_smooth, g_smooth) = out["exact"], out["smooth"]
    # measured: exact 0.0, smooth -8.0e-7 per unit mu; the smooth stack sits 5.1e-6 R from the exact one
    # (eps^2 = 2.5e-3); margin 20x
    assert float(g_exact) == 0.0 and np.isfinite(float(g_smooth)) and float(g_smooth) != 0.0
    assert abs(float(x_smooth - x_exact)) < 1e-4 * R
    with pytest.raises(ValueError, match="smoothing = 1.5 must be a number in"):
        dataclasses.replace(law, smoothing=1.5)
