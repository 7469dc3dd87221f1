"""Time-step limits of jaxrot.stability against their closed forms and the simulator; bad inputs."""

import math
import warnings

import numpy as np
import pytest

import jaxrot
from jaxrot import stability
from jaxrot.forces import total_forces

K, M, R = 1e4, 1.0, 0.5


def params(zeta=0.0, gamma_t=0.0, mass=M):
    """Damping ratio zeta = beta / omega_0 for a sphere of `mass` on a wall."""
    return jaxrot.ContactParams(k_n=K, gamma_n=2 * mass * zeta * math.sqrt(K / mass), gamma_t=gamma_t, mu=0.3)


@pytest.mark.parametrize("zeta", [0.0, 0.05, 0.3, 0.7, 1.0, 2.0])
@pytest.mark.parametrize("damping_velocity", ["half_step", "predicted"])
def test_normal_limit_is_where_the_spectral_radius_crosses_one(zeta, damping_velocity):
    p = params(zeta)
    omega_0, beta = stability.normal_rates(p, M)
    assert omega_0 == pytest.approx(100.0, rel=1e-15) and beta == pytest.approx(zeta * 100.0, rel=1e-15)
    limit = stability.normal_dt_limit(p, M, damping_velocity=damping_velocity)
    b = beta if damping_velocity == "half_step" else 2 * beta  # the predicted velocity doubles the damping
    assert limit == pytest.approx(2 / (b + math.sqrt(b**2 + omega_0**2)), rel=1e-14)
    numeric = stability.numerical_dt_limit(lambda h: stability.normal_step_matrix(omega_0, beta, h, damping_velocity), 1.0)
    assert numeric == pytest.approx(limit, rel=1e-9)


def test_normal_limit_uses_the_effective_mass_and_reduces_to_two_over_omega():
    p = jaxrot.ContactParams(k_n=K)
    assert stability.normal_dt_limit(p, 1.0) == pytest.approx(2 / math.sqrt(K), rel=1e-15)
    assert stability.normal_dt_limit(p, 1.0, 1.0) == pytest.approx(2 / math.sqrt(K / 0.5), rel=1e-15)
    assert stability.normal_dt_limit(p, 2.0, 3.0) == pytest.approx(2 / math.sqrt(K / 1.2), rel=1e-15)
    # a ring of equal masses, two contacts each: the largest eigenvalue of its stiffness is 4 k / m,
    # which the many-contact bound 2 c k / m gives exactly for c = 2
    ring = 8
    stiffness = 2 * np.eye(ring) - np.roll(np.eye(ring), 1, 0) - np.roll(np.eye(ring), -1, 0)
    omega_max = math.sqrt(K * np.linalg.eigvalsh(stiffness).max())
    assert stability.normal_dt_limit(p, 1.0, 1.0, coordination=2) == pytest.approx(2 / omega_max, rel=1e-12)


@pytest.mark.parametrize(
    "kw, rate",
    [
        (dict(), 7 / 2),  # solid sphere on a wall: 1/m + R^2 / (2/5 m R^2)
        (dict(inertia_i=2 / 3 * M * R**2), 5 / 2),  # thin shell on a wall
        (dict(mass_j=M, radius_j=R), 7.0),  # two equal solid spheres
        (dict(mass_j=8.0, radius_j=1.0, inertia_j=0.4 * 8.0), 7 / 2 * (1 + 1 / 8)),  # 1/m_j + R_j^2/I_j = 7/(2 m_j)
    ],
)
def test_tangential_rate(kw, rate):
    p = params(gamma_t=3.0)
    assert stability.tangential_rate(p, M, R, **kw) == pytest.approx(3.0 * rate, rel=1e-14)


@pytest.mark.parametrize("damping_velocity", ["half_step", "predicted"])
def test_tangential_limits_match_the_step_matrix(damping_velocity):
    p = params(gamma_t=20.0)
    rate = stability.tangential_rate(p, M, R)  # 70 / time
    bounded = stability.tangential_dt_limit(p, M, R, damping_velocity=damping_velocity, criterion="bounded")
    monotone = stability.tangential_dt_limit(p, M, R, damping_velocity=damping_velocity, criterion="monotone")
    assert bounded * rate == pytest.approx({"half_step": 2.0, "predicted": 1.0}[damping_velocity], rel=1e-14)
    assert monotone * rate == pytest.approx({"half_step": 1.0, "predicted": 2 / 3}[damping_velocity], rel=1e-14)
    numeric = stability.numerical_dt_limit(lambda h: stability.tangential_step_matrix(rate, h, damping_velocity), 1.0)
    assert numeric == pytest.approx(bounded, rel=1e-9)

    def dominant(h):
        mu = np.linalg.eigvals(stability.tangential_step_matrix(rate, h, damping_velocity))
        return mu[np.argmax(np.abs(mu))]

    # monotone: the dominant eigenvalue is real and positive below the limit, negative above
    assert dominant(0.99 * monotone).real > 0 and dominant(1.01 * monotone).real < 0


def test_many_contacts_lower_the_tangential_limit():
    p = params(gamma_t=20.0)
    one = stability.tangential_dt_limit(p, M, R, mass_j=M, radius_j=R)
    assert stability.tangential_dt_limit(p, M, R, mass_j=M, radius_j=R, coordination=6) == pytest.approx(one / 6)


# ---- against the simulator ----------------------------------------------------

G = 9.81


@pytest.mark.parametrize("damping_velocity", ["half_step", "predicted"])
def test_simulated_resting_contact_is_stable_just_below_the_limit_and_not_above(damping_velocity):
    p = params(zeta=0.3)
    limit = stability.normal_dt_limit(p, M, damping_velocity=damping_velocity)
    floor = jaxrot.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    rest = M * G / K
    amplitude = {}
    for factor in (0.97, 1.03):
        scene = jaxrot.Scene([R], [M], walls=[floor], gravity=[0, 0, -G], dt=factor * limit, orientation=None,
                             friction=False, damping_velocity=damping_velocity, max_overlap=1.0)
        # far beyond Scene's t_c/10 rule, so the state is made without params (which would refuse dt)
        state = scene.init([[0.0, 0.0, R - 1.05 * rest]])
        force, *_ = total_forces(scene, state.x, state.v, state.omega, state.neighbors, state.history, p)
        _, traj = jaxrot.rollout(scene, state.replace(force=force), p, 300, record_every=1)
        swing = np.abs(R - np.asarray(traj.x[:, 0, 2]) - rest) / (0.05 * rest)
        amplitude[factor] = swing[:50].max(), swing[-50:].max()
    early, late = amplitude[0.97]
    assert early < 20 and late < 1e-6  # stable: the 5% push stays in contact and decays
    early, late = amplitude[1.03]
    assert late > 20  # unstable: it grows until the sphere bounces off the floor


# ---- scenes and recommendations -----------------------------------------------


def test_scene_limits_and_warnings():
    radius, mass = [0.5, 0.3, 0.4], [1.0, 0.2, 0.5]
    floor = jaxrot.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    p = jaxrot.ContactParams(k_n=1e4, gamma_n=5.0, gamma_t=1.0, mu=0.3)
    scene = jaxrot.Scene(radius, mass, walls=[floor], dt=1e-4, damping_velocity="half_step")
    limits = stability.scene_limits(scene, p)
    assert limits["contact_duration"] == pytest.approx(scene.shortest_contact_duration(p), rel=1e-15)
    # the most compliant pair: the two lightest solid spheres, 7/2 (1/0.2 + 1/0.5)
    assert limits["tangential_monotone"] == pytest.approx(1 / (3.5 * (5.0 + 2.0)), rel=1e-14)
    assert limits["normal"] == pytest.approx(stability.normal_dt_limit(p, 0.2, 0.5, damping_velocity="half_step"), rel=1e-15)
    assert stability.time_step_warnings(scene, p) == []

    strong = jaxrot.ContactParams(k_n=1e4, gamma_n=5.0, gamma_t=1e3, mu=0.3)  # lambda dt = 2.45
    (message,) = stability.time_step_warnings(scene, strong)
    assert "dt = 0.0001 exceeds" in message and "explicit viscous friction" in message
    assert "only the Coulomb cap" in message and "gamma_t below 408.2" in message
    no_friction = jaxrot.Scene(radius, mass, walls=[floor], dt=1e-4, friction=False, damping_velocity="half_step")
    assert stability.time_step_warnings(no_friction, strong) == []


def test_recommend_dt_follows_the_measured_table():
    p = jaxrot.params_from_restitution(0.7, 1e-2, 1.0, 1.0)
    for damping_velocity in ("half_step", "predicted"):
        coarse = stability.recommend_dt(p, 1.0, 1.0, "1%", damping_velocity=damping_velocity)
        fine = stability.recommend_dt(p, 1.0, 1.0, 1e-3, damping_velocity=damping_velocity)
        assert fine < coarse <= 0.1 * 1e-2
        for dt, target in ((coarse, 1e-2), (fine, 1e-3)):
            assert stability.restitution_error(dt / 1e-2, damping_velocity) == pytest.approx(target, rel=1e-9)
    assert stability.recommend_dt(p, 1.0, 1.0, "50%") == pytest.approx(1e-3, rel=1e-12)  # capped at t_c/10
    # a strong friction lowers it to 0.9 of the friction limit (rate dt < 1, or < 2/3 with "predicted")
    sticky = jaxrot.ContactParams(k_n=p.k_n, gamma_n=p.gamma_n, gamma_t=1e4, mu=0.3)
    dt = stability.recommend_dt(sticky, 1.0, 1.0, "1%", radius_i=0.5, radius_j=0.5, damping_velocity="half_step")
    assert dt == pytest.approx(0.9 / 7e4, rel=1e-12)
    dt = stability.recommend_dt(sticky, 1.0, 1.0, "1%", radius_i=0.5, radius_j=0.5)
    assert dt == pytest.approx(0.9 * (2 / 3) / 7e4, rel=1e-12)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: stability.normal_dt_limit(dict(k_n=1.0), 1.0), "params is a dict; give jaxrot.ContactParams"),
        (lambda: stability.normal_dt_limit(params(), -1.0), r"mass_i = -1.0 must be a scalar finite and > 0"),
        (lambda: stability.normal_dt_limit(params(), [1.0, 2.0]), r"mass_i = \[1.0, 2.0\] must be a scalar"),
        (lambda: stability.normal_dt_limit(params(), 1.0, 0.0), r"mass_j = 0.0 must be a scalar > 0 \(math.inf for a wall\)"),
        (lambda: stability.normal_dt_limit(params(), 1.0, damping_velocity="full"), "damping_velocity = 'full'; choose one of"),
        (lambda: stability.normal_dt_limit(params(), 1.0, coordination=0), "coordination = 0 must be a whole number >= 1"),
        (lambda: stability.normal_dt_limit(jaxrot.ContactParams(k_n=-1.0), 1.0), r"ContactParams.k_n = -1.0 must be"),
        (lambda: stability.tangential_rate(params(), 1.0, 0.5, mass_j=1.0), "radius_j is required"),
        (lambda: stability.tangential_rate(params(), 1.0, np.nan), "radius = nan must be a scalar finite"),
        (lambda: stability.tangential_dt_limit(params(gamma_t=1.0), 1.0, 0.5, criterion="stable"), "criterion = 'stable'"),
        (lambda: stability.recommend_dt(params(), 1.0, target=2.0), r"target = 2.0 must be a relative error in \(0, 1\)"),
        (lambda: stability.recommend_dt(params(), 1.0, target="150%"), r"target = 1.5 must be a relative error"),
        (lambda: stability.recommend_dt(params(), 1.0, target="tight"), "target = 'tight'; give a fraction"),
        (lambda: stability.recommend_dt(jaxrot.ContactParams(k_n=0.0), 1.0), "k_n = 0: there is no contact duration"),
    ],
)
def test_bad_inputs(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_recommend_dt_warns_beyond_the_tables_damping_ratios():
    over = jaxrot.ContactParams(k_n=1e4, gamma_n=2 * 0.8 * math.sqrt(1e4 * 0.5))  # zeta = 0.8 for m_eff = 0.5
    with pytest.warns(RuntimeWarning, match=r"zeta = 0.8 exceeds 0.6, the largest the error table was measured at"):
        stability.recommend_dt(over, 1.0, 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stability.recommend_dt(jaxrot.ContactParams(k_n=1e4, gamma_n=2 * 0.6 * math.sqrt(1e4 * 0.5)), 1.0, 1.0)


@pytest.mark.parametrize("damping_velocity", ["half_step", "predicted"])
def test_recommended_dt_gives_the_target_error_in_simulated_impacts(damping_velocity):
    # Independent of the table: head-on impacts (zeta 0.1, 0.3, 0.6) simulated at the recommended dt
    # and below it (by other factors than the table's), the contact starting at two points between steps.
    # One ensemble: dt fixed, each member's k_n, gamma_n set so that dt = f t_c / (1 + u).
    from helpers import damped_impact
    from jaxrot import ensemble

    target, dt, v0, m_eff = 0.01, 1e-5, 1.0, 0.5  # t_c up to ~1e-3: small overlaps
    probe = jaxrot.params_from_restitution(0.7, 1e-2, 1.0, 1.0)
    f = stability.recommend_dt(probe, 1.0, 1.0, target, damping_velocity=damping_velocity) / 1e-2
    members = [(z, u, phase) for z in (0.1, 0.3, 0.6) for u in (0.0, 0.013, 0.061, 0.117, 0.171) for phase in (0.3, 0.8)]
    t_c = np.array([dt * (1 + u) / f for _, u, _ in members])
    zeta = np.array([z for z, _, _ in members])
    omega_0 = np.pi / t_c / np.sqrt(1 - zeta**2)  # the damped frequency is pi / t_c
    k_n, gamma_n = m_eff * omega_0**2, 2 * m_eff * zeta * omega_0
    scene = jaxrot.Scene([0.5, 0.5], [1.0, 1.0], dt=dt, damping_velocity=damping_velocity)
    starts = [scene.init([[0.0, 0, 0], [1.0 + v0 * (0.5 * tc + phase * dt), 0, 0]], [[v0 / 2, 0, 0], [-v0 / 2, 0, 0]])
              for tc, (_, _, phase) in zip(t_c, members)]
    final = ensemble.run(scene, ensemble.stack_states(scene, starts), jaxrot.ContactParams(k_n=k_n, gamma_n=gamma_n),
                         int(2.5 * t_c.max() / dt))
    e = np.asarray(final.v[:, 1, 0] - final.v[:, 0, 0]) / v0
    exact = np.array([damped_impact(k, g, m_eff, clamp=False)[0] for k, g in zip(k_n, gamma_n)])
    worst = float(np.max(np.abs(e / exact - 1)))
    # the target holds, and the recommendation is not needlessly small (measured: 0.98% with
    # "half_step" at dt = t_c/694, 1.01% with "predicted" at t_c/340, for a 1% target; the band allows
    # 4x below and 10% above: the table interpolates between other samples)
    assert target / 4 < worst <= 1.1 * target, (f, worst)
