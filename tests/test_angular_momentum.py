"""Total angular momentum in an oblique, frictional, spinning collision."""

import numpy as np

import jaxrot

PARAMS = jaxrot.ContactParams(k_n=1e4, gamma_n=10.0, gamma_t=5.0, mu=0.3)


def oblique(contact_arm):
    scene = jaxrot.Scene([0.5, 0.3], [1.0, 0.4], dt=1e-4, contact_arm=contact_arm)
    x = np.array([[0.0, 0, 0], [0.9, 0.35, 0.1]])
    v = np.array([[1.0, 0, 0], [-1.5, 0, 0.2]])
    omega = np.array([[0.0, 2.0, 5.0], [1.0, 0, -3.0]])
    state = scene.init(x, v, omega, params=PARAMS)
    _, traj = jaxrot.run(scene, state, PARAMS, 1000, record_every=10)
    mass = np.asarray(scene.mass)[None, :, None]
    inertia = np.asarray(scene.inertia)[None, :, None]
    L = np.sum(mass * np.cross(traj.x, traj.v) + inertia * traj.omega, axis=1)
    L0 = np.asarray(jaxrot.angular_momentum(scene, state))
    spin_change = np.abs(np.asarray(traj.omega[-1] - omega)).max()
    return np.abs(L - L0).max(), spin_change


def test_contact_point_arms_conserve_angular_momentum_to_roundoff():
    violation, spin_change = oblique("contact_point")
    assert spin_change > 0.1  # friction really acted
    assert violation < 2e-14  # measured 4.0e-15 (|L| ~ 1): a margin of 5x


def test_lecture_arms_violate_it_by_the_overlap_torque():
    violation, spin_change = oblique("radius")
    assert spin_change > 0.1
    # the arms R_i + R_j exceed |x_ij| by the overlap: a small but visible violation
    # (measured 3.7e-4; a band of 2x either way)
    assert 1.9e-4 < violation < 7.5e-4
