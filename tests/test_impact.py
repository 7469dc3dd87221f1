"""Two-sphere normal impact against the closed-form spring-dashpot collision."""

import math

import numpy as np
import pytest

import jaxrot
from helpers import damped_impact, head_on

K = 1e4
M_EFF = 0.5  # two unit masses


def gamma_for(zeta):
    """Damping giving the damping ratio zeta = beta / omega_0 for the pair."""
    return 2 * M_EFF * zeta * math.sqrt(K / M_EFF)


@pytest.mark.parametrize("clamp", [False, True], ids=["lecture", "clamped"])
@pytest.mark.parametrize("zeta", [0.1, 0.6])
def test_restitution_and_duration_converge_with_half_step_damping(clamp, zeta):
    gamma = gamma_for(zeta)
    e_exact, t_exact = damped_impact(K, gamma, M_EFF, clamp)
    errors_e, errors_t = [], []
    for steps_per_contact in (50, 100, 200):
        dt = t_exact / steps_per_contact
        e, t_c, _, _ = head_on(dt, K, gamma, clamp, damping_velocity="half_step")
        # First order in dt (the dashpot sees half-step velocities); bounds that shrink with dt.
        assert abs(e - e_exact) <= 1.0 * dt / t_exact, (steps_per_contact, e, e_exact)
        assert abs(t_c - t_exact) <= 1.0 * dt, (steps_per_contact, t_c, t_exact)
        errors_e.append(abs(e - e_exact))
        errors_t.append(abs(t_c - t_exact))
    # the duration error halves with dt (observed order 1)
    for coarse, fine in zip(errors_t, errors_t[1:]):
        assert 1.6 < coarse / fine < 2.5
    if clamp:
        # the clamped contact force is continuous at its end: e converges cleanly at order 1
        for coarse, fine in zip(errors_e, errors_e[1:]):
            assert 1.6 < coarse / fine < 2.5


@pytest.mark.parametrize("clamp", [False, True], ids=["lecture", "clamped"])
@pytest.mark.parametrize("zeta", [0.1, 0.3, 0.6])
def test_restitution_and_duration_converge_with_predicted_damping(clamp, zeta):
    """The default damping velocity at a whole number of steps per contact, the contact starting 0.3 dt
    after a step: second order for the lecture's law (the errors of the start and the end cancel to
    first order there; over other dt and start phases the worst error is first order, see
    test_stability.test_recommended_dt_gives_the_target_error_in_simulated_impacts); the clamp's
    kink leaves order 1."""
    gamma = gamma_for(zeta)
    e_exact, t_exact = damped_impact(K, gamma, M_EFF, clamp)
    errors_e, errors_t = [], []
    for steps_per_contact in (50, 100, 200):
        dt = t_exact / steps_per_contact
        e, t_c, _, _ = head_on(dt, K, gamma, clamp)
        h = dt / t_exact
        if clamp:
            assert abs(e - e_exact) <= 0.15 * h, (steps_per_contact, e, e_exact)
            assert abs(t_c - t_exact) <= 0.15 * dt
        else:
            assert abs(e - e_exact) <= 2.5 * h**2, (steps_per_contact, e, e_exact)
            assert abs(t_c - t_exact) <= 0.15 * dt
        errors_e.append(abs(e - e_exact))
        errors_t.append(abs(t_c - t_exact))
    ratios_e = [coarse / fine for coarse, fine in zip(errors_e, errors_e[1:])]
    if clamp:
        assert all(1.6 < r < 2.5 for r in ratios_e)  # order 1
    else:
        assert all(3.2 < r < 4.8 for r in ratios_e)  # order 2
        assert all(3.2 < c / f < 4.8 for c, f in zip(errors_t, errors_t[1:]))


def test_clamp_changes_the_outcome_as_predicted():
    gamma = gamma_for(0.3)
    e_lecture, _ = damped_impact(K, gamma, M_EFF, clamp=False)
    e_clamped, _ = damped_impact(K, gamma, M_EFF, clamp=True)
    assert e_clamped > e_lecture + 0.05  # no attraction at the end of the contact: more rebound
    dt = damped_impact(K, gamma, M_EFF, True)[1] / 200
    e, _, traj, _ = head_on(dt, K, gamma, clamp=True)
    assert np.all(np.asarray(traj.force[:, 0, 0]) <= 0.0)  # sphere 0 is only ever pushed back (-x)
    assert abs(e - e_clamped) < 0.01


def test_undamped_collision_conserves_kinetic_energy():
    t_c = damped_impact(K, 0.0, M_EFF, False)[1]
    for steps_per_contact in (50, 100):
        dt = t_c / steps_per_contact
        e, _, traj, _ = head_on(dt, K, 0.0, clamp=False)
        # velocity Verlet: the energy error of a whole collision is second order in dt
        assert abs(1 - e**2) <= 0.2 * (dt / t_c) ** 2
        assert abs(e) > 0.99


@pytest.mark.parametrize("zeta", [0.0, 0.3])
def test_linear_momentum_is_exact_to_roundoff(zeta):
    gamma = gamma_for(zeta)
    dt = damped_impact(K, gamma, M_EFF, False)[1] / 50
    _, _, traj, scene = head_on(dt, K, gamma, clamp=False, v0=1.3)
    p = np.sum(np.asarray(scene.mass)[None, :, None] * np.asarray(traj.v), axis=1)
    np.testing.assert_allclose(p, 0.0, atol=1e-14)


def test_params_from_restitution_round_trip():
    m_i, m_j = 2.0, 3.0
    params = jaxrot.params_from_restitution(0.7, 0.01, m_i, m_j)
    m_eff = m_i * m_j / (m_i + m_j)
    e, t_c = damped_impact(params.k_n, params.gamma_n, m_eff, clamp=False)
    assert e == pytest.approx(0.7, rel=1e-12)
    assert t_c == pytest.approx(0.01, rel=1e-12)
    assert jaxrot.contact_duration(params, m_i, m_j) == pytest.approx(0.01, rel=1e-12)
    wall = jaxrot.params_from_restitution(0.5, 0.02, m_i)  # mass_j defaults to a wall
    assert jaxrot.contact_duration(wall, m_i) == pytest.approx(0.02, rel=1e-12)


def test_polydisperse_impact_uses_the_effective_mass():
    # radii 0.3 and 0.7, masses 1 and 4: the pair's effective mass is 0.8
    m_i, m_j, k, gamma = 1.0, 4.0, 1e4, 30.0
    m_eff = m_i * m_j / (m_i + m_j)
    e_exact, t_c = damped_impact(k, gamma, m_eff, clamp=False)
    scene = jaxrot.Scene([0.3, 0.7], [m_i, m_j], dt=t_c / 400)
    params = jaxrot.ContactParams(k_n=k, gamma_n=gamma)
    v = np.array([[1.6, 0, 0], [-0.4, 0, 0]])  # zero total momentum, relative speed 2
    state = scene.init(np.array([[0.0, 0, 0], [1.0 + 2 * 0.3 * t_c + 1e-4, 0, 0]]), v, params=params)
    final = jaxrot.run(scene, state, params, 1000)
    v_rel = float(final.v[1, 0] - final.v[0, 0])
    assert v_rel / 2.0 == pytest.approx(e_exact, abs=1.0 / 400)  # the first-order bound of the test above
    np.testing.assert_allclose(np.asarray(jaxrot.momentum(scene, final)), 0.0, atol=1e-14)
