"""Quaternion algebra and free rotation at constant omega."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import quaternion

RNG = np.random.default_rng(0)


def random_unit_quaternions(n):
    return quaternion.normalize(jnp.asarray(RNG.normal(size=(n, 4))))


def test_product_rotation_and_matrix_agree():
    q = random_unit_quaternions(8)
    r = jnp.asarray(RNG.normal(size=(8, 3)))
    via_matrix = jnp.einsum("nij,nj->ni", quaternion.to_matrix(q), r)
    np.testing.assert_allclose(quaternion.rotate(q, r), via_matrix, atol=1e-14)
    # the product composes rotations: rotating by b then by a is rotating by a b
    a, b = random_unit_quaternions(8), random_unit_quaternions(8)
    np.testing.assert_allclose(
        quaternion.rotate(quaternion.multiply(a, b), r), quaternion.rotate(a, quaternion.rotate(b, r)), atol=1e-14
    )
    # q q* = 1 for unit quaternions
    np.testing.assert_allclose(quaternion.multiply(q, quaternion.conjugate(q)), [[1, 0, 0, 0]] * 8, atol=1e-15)
    # |A r| = |r| and det A = 1
    np.testing.assert_allclose(jnp.linalg.det(quaternion.to_matrix(q)), 1.0, atol=1e-14)


def test_axis_angle_rotates_as_expected():
    q = quaternion.from_axis_angle(jnp.array([0.0, 0.0, 2.0]), math.pi / 2)
    np.testing.assert_allclose(quaternion.rotate(q, jnp.array([1.0, 0, 0])), [0, 1, 0], atol=1e-15)
    assert float(quaternion.rotation_angle(q)) == pytest.approx(math.pi / 2, rel=1e-14)


def spin(orientation, omega, dt, n_steps):
    scene = jaxrot.Scene([0.5], [1.0], dt=dt, orientation=orientation)
    state = scene.init(np.zeros((1, 3)), omega=np.asarray(omega, float)[None])
    return jaxrot.run(scene, state, jaxrot.ContactParams(k_n=0.0), n_steps, chunk_steps=n_steps)


OMEGA = np.array([0.3, -1.2, 2.0])
W = float(np.linalg.norm(OMEGA))


def test_exponential_map_gives_the_exact_angle():
    dt, n = 1e-2, 100  # total angle 2.36 rad, below pi so the angle is unambiguous
    state = spin("exponential", OMEGA, dt, n)
    exact = quaternion.from_axis_angle(jnp.asarray(OMEGA), W * dt * n)
    np.testing.assert_allclose(np.asarray(state.q[0]), np.asarray(exact), atol=1e-13)


def test_lecture_update_has_its_known_angle_error():
    dt, n = 1e-2, 100
    state = spin("lecture", OMEGA, dt, n)
    # normalise(1 + dt/2 (0, omega)) is a rotation by 2 atan(|omega| dt / 2) about omega
    known = quaternion.from_axis_angle(jnp.asarray(OMEGA), n * 2 * math.atan(W * dt / 2))
    np.testing.assert_allclose(np.asarray(state.q[0]), np.asarray(known), atol=1e-13)
    angle_error = n * (W * dt - 2 * math.atan(W * dt / 2))
    assert angle_error == pytest.approx(n * (W * dt) ** 3 / 12, rel=1e-3)  # third order per step
    assert angle_error > 1e-6  # and visibly not exact


@pytest.mark.parametrize("orientation", ["lecture", "exponential"])
def test_unit_norm_is_kept_over_a_hundred_thousand_steps(orientation):
    state = spin(orientation, OMEGA, 1e-3, 100_000)
    assert abs(float(jnp.linalg.norm(state.q[0])) - 1.0) < 1e-14
    np.testing.assert_allclose(np.asarray(state.omega[0]), OMEGA, rtol=1e-15)


def test_orientation_off_leaves_q_untouched_and_exponential_map_is_smooth_at_rest():
    state = spin(None, OMEGA, 1e-2, 10)
    np.testing.assert_array_equal(np.asarray(state.q[0]), [1.0, 0, 0, 0])
    g = jax.grad(lambda w: quaternion.update_exponential(jnp.array([1.0, 0, 0, 0]), w, 0.1)[1])(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(g, [0.05, 0, 0], atol=1e-15)
