"""Every bad input gets a message that says what to change; run-time flags keep the last good state."""


import numpy as np
import pytest

import jaxrot

R2, M2 = np.full(2, 0.5), np.ones(2)
X2 = np.array([[0.0, 0, 0], [2.0, 0, 0]])
PARAMS = jaxrot.ContactParams(k_n=1e4, gamma_n=10.0, gamma_t=1.0, mu=0.3)
DT = 1e-4


def scene2(**kw):
    kw.setdefault("dt", DT)
    return jaxrot.Scene(R2, M2, **kw)


@pytest.mark.parametrize(
    "radius, mass, match",
    [
        ([0.5, -0.5], M2, r"radius\[1\] = -0.5 must be finite and > 0"),
        ([0.5, 0.0], M2, r"radius\[1\] = 0.0 must be finite and > 0"),
        (R2, [1.0, 0.0], r"mass\[1\] = 0.0 must be finite and > 0"),
        (R2, [1.0, np.nan], r"mass\[1\] = nan must be finite"),
        (R2, [1.0, 1.0, 1.0], r"mass must have shape \(2,\)"),
        ([[0.5, 0.5]], M2, r"radius must have shape \(N,\)"),
        ([], [], r"radius is empty"),
    ],
)
def test_bad_radius_or_mass(radius, mass, match):
    with pytest.raises(ValueError, match=match):
        jaxrot.Scene(radius, mass, dt=DT)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(dt=None), "dt is required"),
        (dict(dt=-1.0), r"dt = -1.0 must be finite and > 0"),
        (dict(box=[10.0, 10.0]), "box .* must be three finite edge lengths"),
        (dict(box=[10.0, 10.0, -1.0]), "box .* must be three finite edge lengths"),
        (dict(box=[10.0, 10.0, 2.0]), "too small for the minimum-image convention"),
        (dict(gravity=[0.0, -9.81]), "gravity must be a 3-vector"),
        (dict(walls=[((0, 0, 0), (0, 0, 1))]), r"walls\[0\] is a tuple; give jaxrot.Plane"),
        (dict(orientation="euler"), "orientation = 'euler'; choose one of"),
        (dict(damping_velocity="full"), "damping_velocity = 'full'; choose one of"),
        (dict(skin=0.0), "skin = 0.0 must be finite and > 0"),
        (dict(inertia=[1.0, -1.0]), r"inertia\[1\] = -1.0 must be finite and > 0"),
        (dict(max_overlap=2.0), r"max_overlap = 2.0 must be a number in \(0, 2\)"),
        (dict(max_overlap=float("inf")), r"max_overlap = inf must be a number in \(0, 2\)"),
        (dict(max_overlap="0.3"), r"max_overlap = '0.3' must be a number in \(0, 2\)"),
    ],
)
def test_bad_scene_options(kw, match):
    with pytest.raises(ValueError, match=match):
        scene2(**kw)


def test_bad_plane():
    with pytest.raises(ValueError, match="Plane normal is zero"):
        jaxrot.Plane((0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError, match="Plane point must be a 3-vector"):
        jaxrot.Plane((0, 0), (0, 0, 1))


@pytest.mark.parametrize("name", ["k_n", "gamma_n", "gamma_t", "mu"])
def test_negative_parameters_are_refused(name):
    values = dict(k_n=1e4, gamma_n=1.0, gamma_t=1.0, mu=0.3)
    values[name] = -1.0
    with pytest.raises(ValueError, match=f"ContactParams.{name} = -1.0 is negative"):
        scene2().init(X2, params=jaxrot.ContactParams(**values))


def test_dt_above_a_tenth_of_the_contact_duration_is_refused():
    t_c = jaxrot.contact_duration(PARAMS, 1.0, 1.0)
    scene = scene2(dt=0.2 * t_c)
    with pytest.raises(ValueError, match=rf"shortest contact duration t_c = {t_c:.6g}"):
        scene.init(X2, params=PARAMS)
    state = scene.init(X2)  # without params nothing to check yet
    with pytest.raises(ValueError, match="exceeds 0.1 of the shortest contact duration"):
        jaxrot.run(scene, state, PARAMS, 10)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(x=np.zeros((3, 3))), r"x must have shape \(2, 3\)"),
        (dict(x=np.array([[0.0, 0, 0], [np.nan, 0, 0]])), r"x of sphere 1 is not finite"),
        (dict(v=np.array([[0.0, 0, 0], [np.inf, 0, 0]])), r"v of sphere 1 is not finite"),
        (dict(omega=np.zeros((2, 4))), r"omega must have shape \(2, 3\)"),
        (dict(q=np.zeros((2, 4))), r"q of sphere 0 has \|q\| = 0"),
    ],
)
def test_bad_initial_state(kw, match):
    kw.setdefault("x", X2)
    with pytest.raises(ValueError, match=match):
        scene2().init(**kw)


def test_sphere_behind_a_wall_is_refused():
    floor = jaxrot.Plane((0, 0, 0), (0, 0, 1))
    with pytest.raises(ValueError, match=r"sphere 1 at \[2.0, 0.0, -0.1\] is behind walls\[0\]"):
        scene2(walls=[floor]).init(X2 + np.array([0, 0, 1.0]) * [[1], [0]] - [[0, 0, 0], [0, 0, 0.1]])
    with pytest.raises(ValueError, match=r"sphere 0 .* is too deep into walls\[0\]"):
        scene2(walls=[floor]).init(np.array([[0.0, 0, 0.2], [2.0, 0, 1.0]]))


def test_run_arguments():
    scene = scene2()
    state = scene.init(X2, params=PARAMS)
    with pytest.raises(ValueError, match="n_steps = -1 must be a whole number"):
        jaxrot.run(scene, state, PARAMS, -1)
    with pytest.raises(ValueError, match="record_every = 3 must be > 0 and divide n_steps = 10"):
        jaxrot.run(scene, state, PARAMS, 10, record_every=3)
    with pytest.raises(ValueError, match="state has 2 spheres but the scene has 3"):
        jaxrot.run(jaxrot.Scene(np.full(3, 0.5), np.ones(3), dt=DT), state, PARAMS, 10)
    with pytest.raises(ValueError, match="params is a dict"):
        jaxrot.run(scene, state, dict(k_n=1.0), 10)


def test_non_finite_mid_run_stops_with_the_last_good_state():
    scene = scene2()
    state = scene.init(X2, v=np.array([[1.0, 0, 0], [-1.0, 0, 0]]), params=PARAMS)
    good = jaxrot.run(scene, state, PARAMS, 30)
    poisoned = good.replace(force=good.force.at[0, 0].set(np.inf))  # blows up in the next step
    with pytest.raises(jaxrot.SimulationError, match="at step 30 .*NaN or infinite") as info:
        jaxrot.run(scene, poisoned, PARAMS, 100, record_every=10)
    last = info.value.state
    assert int(last.step) == 30 and int(last.error) == 0
    assert np.all(np.isfinite(np.asarray(last.x)))
    np.testing.assert_array_equal(np.asarray(last.x), np.asarray(good.x))
    assert len(info.value.trajectory) == 0


def test_an_unresolved_collision_stops_naming_dt_and_keeps_frames():
    # at dt = t_c / 10 a head-on impact that reaches ~60% overlap gains more than a quarter of its
    # overlap per step past the guard: the integration does not resolve it
    k = 1e4
    t_c = jaxrot.contact_duration(jaxrot.ContactParams(k_n=k), 1.0, 1.0)
    scene = jaxrot.Scene(R2, M2, dt=0.0999 * t_c)
    params = jaxrot.ContactParams(k_n=k)
    v0 = 21.0  # peak overlap v_rel sqrt(m_eff / k) = 0.3 = 60% of the radius
    state = scene.init(np.array([[0.0, 0, 0], [1.5, 0, 0]]), v=np.array([[v0, 0, 0], [-v0, 0, 0]]), params=params)
    with pytest.raises(jaxrot.SimulationError, match=r"too fast for dt.*reduce dt") as info:
        jaxrot.run(scene, state, params, 200, record_every=1)
    err = info.value
    assert err.error & jaxrot.errors.UNRESOLVED_CONTACT
    assert f"dt = {scene.dt:g}" in str(err)
    last = err.state
    overlap = 1.0 - float(np.linalg.norm(np.asarray(last.x[1] - last.x[0])))
    assert 0 < overlap <= scene.max_overlap * 0.5  # the last good state is still within the guard
    assert len(err.trajectory) == int(last.step)  # every frame up to it is kept
    assert int(err.trajectory.step[-1]) == int(last.step)


def test_a_soft_spring_is_a_warning_that_advises_stiffening_not_a_stop():
    # the same impact at dt = t_c / 50: the overlap passes the guard over many steps (v sqrt(m/k)):
    # LAMMPS runs it, so does jaxrot, with a warning whose advice is the spring, not dt
    k = 1e4
    t_c = jaxrot.contact_duration(jaxrot.ContactParams(k_n=k), 1.0, 1.0)
    scene = jaxrot.Scene(R2, M2, dt=t_c / 50)
    params = jaxrot.ContactParams(k_n=k)
    state = scene.init(np.array([[0.0, 0, 0], [1.5, 0, 0]]), v=np.array([[21.0, 0, 0], [-21.0, 0, 0]]), params=params)
    with pytest.warns(RuntimeWarning, match=r"soft for these impact speeds.*stiffen k_n") as caught:
        final = jaxrot.run(scene, state, params, 600)
    assert not any("reduce dt" in str(w.message) for w in caught)
    assert int(final.error) == jaxrot.errors.LARGE_OVERLAP  # recorded, not fatal
    # an elastic collision: the spheres bounced back with their speed (energy to 0.2 (dt/t_c)^2)
    np.testing.assert_allclose(np.asarray(final.v[:, 0]), [-21.0, 21.0], rtol=1e-3)


def test_law_must_be_a_contact_law():
    with pytest.raises(ValueError, match="law = 3 is not a contact law"):
        scene2(law=3)
    law = jaxrot.SpringDashpotHaffWerner(clamp_normal=True, friction=False)
    assert scene2(law=law).law is law


def test_a_soft_pour_that_lammps_runs_is_not_stopped():
    # 216 spheres dropped into an open box from up to 7.5 (k_n = 2e3, m = 1, dt = t_c / 50): the
    # impacts pass 30% overlap around step 900 (measured 34.6%) over tens of steps each. Before, the
    # guard stopped this run with the advice to reduce dt; now it warns and the pile settles.
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(*[np.arange(6)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = np.empty((216, 3))
    x[:, :2] = 1.2 * g[:, :2] + 0.6 + rng.uniform(-0.1, 0.1, (216, 2))
    x[:, 2] = 1.0 + 1.3 * g[:, 2]
    params = jaxrot.ContactParams(k_n=2e3, gamma_n=1.0, gamma_t=5.0, mu=0.5)
    walls = [w for w in jaxrot.box_walls((0, 0, 0), (7.2, 7.2, 20)) if w.normal[2] >= 0]
    t_c = float(jaxrot.contact_duration(params, 1.0, 1.0))
    scene = jaxrot.Scene(np.full(216, 0.5), np.ones(216), walls=walls, gravity=(0, 0, -9.81), dt=t_c / 50)
    state = scene.init(x, params=params)
    with pytest.warns(RuntimeWarning, match="soft for these impact speeds") as caught:
        final = jaxrot.run(scene, state, params, 4000)
    assert not any("reduce dt" in str(w.message) for w in caught)
    assert int(final.error) == jaxrot.errors.LARGE_OVERLAP and int(final.step) == 4000
    energy = jaxrot.energy(scene, final, params)
    assert float(energy["kinetic"]) < 0.02 * float(jaxrot.energy(scene, state, params)["gravitational"])
    assert float(np.min(np.asarray(final.x[:, 2]))) > 0.3  # everything rests on the floor, in the box
