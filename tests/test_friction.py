"""Haff-Werner friction on a floor and on an incline, against rigid-body closed forms."""

import math

import numpy as np
import pytest

import jaxrot

R, M, G, K = 0.5, 1.0, 9.81, 1e5
T_C = math.pi * math.sqrt(M / K)  # sphere-wall contact duration scale
DT = T_C / 50


def sphere_on_plane(normal, v0=(0.0, 0.0, 0.0), mu=0.5, gamma_t=50.0):
    """One sphere resting (at its equilibrium overlap) on the plane through 0 with `normal`."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    wall = jaxrot.Plane((0.0, 0.0, 0.0), normal)
    gravity = np.array([0.0, 0.0, -G])
    scene = jaxrot.Scene([R], [M], walls=[wall], gravity=gravity, dt=DT)
    params = jaxrot.ContactParams(k_n=K, gamma_n=2 * 0.5 * math.sqrt(K * M), gamma_t=gamma_t, mu=mu)
    overlap = M * G * normal[2] / K  # the normal component of gravity held by the spring
    x = ((R - overlap) * normal)[None]
    state = scene.init(x, np.asarray(v0, float)[None], params=params)
    return scene, state, params


def test_sliding_sphere_ends_rolling_at_five_sevenths():
    v0 = 1.0
    scene, state, params = sphere_on_plane((0, 0, 1), v0=(v0, 0, 0))
    # Coulomb phase (slip falls at 7/2 mu g) then a viscous tail of time 2m/(7 gamma_t)
    state = jaxrot.run(scene, state, params, 2000)
    v, omega = np.asarray(state.v[0]), np.asarray(state.omega[0])
    assert v[0] == pytest.approx(5 / 7 * v0, rel=1e-9)
    assert R * omega[1] == pytest.approx(v[0], rel=1e-9)  # rolling: no slip at the contact
    assert abs(v[2]) < 1e-9 and abs(v[1]) < 1e-12


def _downhill_acceleration(theta, mu):
    normal = (math.sin(theta), 0.0, math.cos(theta))
    downhill = np.array([math.cos(theta), 0.0, -math.sin(theta)])
    scene, state, params = sphere_on_plane(normal, mu=mu)
    _, traj = jaxrot.run(scene, state, params, 1000, record_every=500)
    t = np.asarray(traj.step) * DT
    speed = np.asarray(traj.v[:, 0]) @ downhill
    # after the transient (time 2m / (7 gamma_t) = 6 ms) the acceleration is constant
    return (speed[1] - speed[0]) / (t[1] - t[0])


def test_incline_rolls_at_five_sevenths_g_sin_theta_when_friction_suffices():
    theta, mu = math.radians(20), 0.5
    assert math.tan(theta) < 3.5 * mu  # rolling needs F_t = 2/7 m g sin(theta) <= mu m g cos(theta)
    assert _downhill_acceleration(theta, mu) == pytest.approx(5 / 7 * G * math.sin(theta), rel=1e-7)


def test_incline_slides_at_g_sin_minus_mu_cos_when_it_does_not():
    theta, mu = math.radians(40), 0.1
    assert math.tan(theta) > 3.5 * mu
    expected = G * (math.sin(theta) - mu * math.cos(theta))
    assert _downhill_acceleration(theta, mu) == pytest.approx(expected, rel=1e-7)


def test_friction_off_leaves_spin_untouched():
    normal = (0.0, 0.0, 1.0)
    wall = jaxrot.Plane((0.0, 0.0, 0.0), normal)
    scene = jaxrot.Scene([R], [M], walls=[wall], gravity=[0, 0, -G], dt=DT, friction=False)
    params = jaxrot.ContactParams(k_n=K, gamma_n=100.0, gamma_t=50.0, mu=0.5)
    state = scene.init([[0, 0, R - M * G / K]], v=[[1.0, 0, 0]], omega=[[0, 0, 3.0]], params=params)
    state = jaxrot.run(scene, state, params, 200)
    np.testing.assert_allclose(np.asarray(state.v[0, 0]), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(state.omega[0]), [0, 0, 3.0], rtol=1e-12)


def test_rolling_speed_follows_the_moment_of_inertia():
    # a thin spherical shell, I = 2/3 m R^2: the friction impulse J ends the slip when
    # v0 - J/m = R^2 J / I, so v = v0 / (1 + I / (m R^2)) = 3/5 v0
    wall = jaxrot.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    scene = jaxrot.Scene([R], [M], walls=[wall], gravity=[0, 0, -G], dt=DT, inertia=[2 / 3 * M * R**2])
    params = jaxrot.ContactParams(k_n=K, gamma_n=2 * 0.5 * math.sqrt(K * M), gamma_t=50.0, mu=0.5)
    state = scene.init([[0, 0, R - M * G / K]], v=[[1.0, 0, 0]], params=params)
    state = jaxrot.run(scene, state, params, 2000)
    assert float(state.v[0, 0]) == pytest.approx(0.6, rel=1e-9)
