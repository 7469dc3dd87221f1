"""The smooth law of jaxrot.laws.smooth: converges to the exact law, and has a gradient in mu where it sticks."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot.laws import haff_werner_tangential
from jaxrot.laws.smooth import SmoothSpringDashpotHaffWerner, smooth_haff_werner_tangential

R, M, G, K = 0.5, 1.0, 9.81, 1e4
T_C = math.pi * math.sqrt(M / K)
DT = T_C / 50


def test_soft_coulomb_cap_converges_linearly_to_the_exact_law():
    # slip across the switch gamma_t |v_s| = mu |F_n| (at |v_s| = 1 here), along x
    slip = np.linspace(0.0, 3.0, 3001)
    v_s = jnp.asarray(np.stack([slip, 0 * slip, 0 * slip]))
    f_n, gamma_t, mu = 10.0, 3.0, 0.3
    exact = np.asarray(haff_werner_tangential(v_s, f_n, gamma_t, mu))
    diffs = []
    for eps in (1e-1, 1e-2, 1e-3):
        soft = np.asarray(smooth_haff_werner_tangential(v_s, f_n, gamma_t, mu, eps))
        assert np.all(np.abs(soft[0]) <= np.abs(exact[0]) + 1e-15)  # never above the exact cap
        diffs.append(np.max(np.abs(soft - exact)))
    diffs = np.asarray(diffs)
    print("\n  max |F_t soft - exact| for eps = 1e-1, 1e-2, 1e-3:", diffs)
    # worst case at the switch: mu F_n eps / (1 + eps), proportional to eps
    np.testing.assert_allclose(diffs, mu * f_n * np.array([1e-1, 1e-2, 1e-3]) / (1 + np.array([1e-1, 1e-2, 1e-3])),
                               rtol=1e-3)
    # zero slip: no force, finite gradient
    g = jax.grad(lambda s: jnp.sum(smooth_haff_werner_tangential(jnp.array([s, 0.0, 0.0]), f_n, gamma_t, mu, 1e-2)))(0.0)
    assert np.isfinite(g) and g < 0


def sliding_sphere(law, v0=1.0, n=300):
    """A sphere launched sliding on a floor: Coulomb phase, then viscous approach to rolling."""
    floor = jaxrot.Plane((0, 0, 0), (0, 0, 1))
    scene = jaxrot.Scene([R], [M], walls=[floor], gravity=(0, 0, -G), dt=DT, law=law)
    params = jaxrot.ContactParams(k_n=K, gamma_n=2 * 0.5 * math.sqrt(K * M), gamma_t=5.0, mu=0.2)
    state = scene.init([[0, 0, R - M * G / K]], v=[[v0, 0, 0]], params=params)
    return np.asarray(jaxrot.run(scene, state, params, n).v[0, 0])


def test_smooth_law_converges_to_the_exact_law_in_a_simulation():
    exact = sliding_sphere(None)
    errors = np.array([abs(sliding_sphere(SmoothSpringDashpotHaffWerner(smoothing=eps)) - exact)
                       for eps in (1e-1, 1e-2)])
    print("\n  |v_x smooth - exact| after 300 steps, eps = 1e-1, 1e-2:", errors)
    assert errors[0] > 0 and errors[1] < errors[0] / 5  # at least linear convergence


def test_smooth_onset_converges_in_the_rebound_velocity():
    # a sphere dropped onto a floor: the ramp changes the dashpot's impulse by O(eps)
    def rebound(law):
        floor = jaxrot.Plane((0, 0, 0), (0, 0, 1))
        scene = jaxrot.Scene([R], [M], walls=[floor], dt=T_C / 400, law=law)
        params = jaxrot.ContactParams(k_n=K, gamma_n=10.0)
        state = scene.init([[0, 0, R + 1e-3 * 0.37]], v=[[0, 0, -1.0]], params=params)
        return float(jaxrot.run(scene, state, params, 1000).v[0, 2])

    exact = rebound(None)
    errors = np.array([abs(rebound(SmoothSpringDashpotHaffWerner(smoothing=e, smooth_onset=True)) - exact)
                       for e in (2e-3, 1e-3)])
    print("\n  |rebound smooth onset - exact|, eps = 2e-3, 1e-3 (ramp 1e-3, 5e-4 vs overlap 1e-2):", errors)
    assert errors[1] > 0
    assert errors[0] / errors[1] == pytest.approx(2.0, rel=0.1)  # proportional to eps


def _incline_final_speed(law):
    theta = math.radians(15)
    normal = np.array([math.sin(theta), 0, math.cos(theta)])
    scene = jaxrot.Scene([R], [M], walls=[jaxrot.Plane((0, 0, 0), normal)], gravity=(0, 0, -G), dt=DT, law=law)
    params = jaxrot.ContactParams(k_n=K, gamma_n=2 * 0.5 * math.sqrt(K * M), gamma_t=50.0, mu=0.5)
    assert math.tan(theta) < 3.5 * params.mu  # rolls: the contact sticks throughout
    state = scene.init(((R - M * G * normal[2] / K) * normal)[None], params=params)

    def speed(mu):
        p = jaxrot.ContactParams(k_n=params.k_n, gamma_n=params.gamma_n, gamma_t=params.gamma_t, mu=mu)
        return jnp.sum(jaxrot.rollout(scene, state, p, 200).v[0] ** 2)

    return jax.value_and_grad(speed)(jnp.asarray(0.5))


def test_smooth_law_has_a_gradient_in_mu_where_the_exact_law_sticks():
    value, grad = _incline_final_speed(None)
    assert float(grad) == 0.0  # sticking: the exact law does not depend on mu
    value_s, grad_s = _incline_final_speed(SmoothSpringDashpotHaffWerner(smoothing=0.1))
    print(f"\n  d v^2 / d mu in a sticking contact: exact {float(grad)}, smooth (eps 0.1) {float(grad_s):.3e}")
    assert np.isfinite(float(grad_s)) and float(grad_s) != 0.0
    assert float(grad_s) < 0  # more friction capacity, slightly less slip, less speed
    assert float(value_s) == pytest.approx(float(value), rel=1e-2)


def test_smoothing_must_be_non_negative():
    with pytest.raises(ValueError, match=r"smoothing = -0.1 must be a number >= 0"):
        SmoothSpringDashpotHaffWerner(smoothing=-0.1)
    with pytest.raises(ValueError, match=r"smooth_onset=True needs smoothing > 0"):
        SmoothSpringDashpotHaffWerner(smoothing=0.0, smooth_onset=True)
