"""Spheres at rest under gravity: the static overlaps are m g / k and nothing creeps."""

import math

import numpy as np
import pytest

import jaxrot

R, M, G, K = 0.5, 1.0, 9.81, 1e5
DT = math.pi * math.sqrt(0.5 * M / K) / 50
PARAMS = jaxrot.ContactParams(k_n=K, gamma_n=0.5 * 2 * math.sqrt(K * M), gamma_t=20.0, mu=0.5)
FLOOR = jaxrot.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))


def test_sphere_settles_at_overlap_mg_over_k_and_stays():
    scene = jaxrot.Scene([R], [M], walls=[FLOOR], gravity=[0, 0, -G], dt=DT)
    state = scene.init([[0.0, 0.0, R]], params=PARAMS)  # just touching
    state = jaxrot.run(scene, state, PARAMS, 4000)
    overlap = R - float(state.x[0, 2])
    assert overlap == pytest.approx(M * G / K, rel=1e-9)
    later = jaxrot.run(scene, state, PARAMS, 4000)
    assert abs(float(later.x[0, 2] - state.x[0, 2])) < 1e-14
    assert np.abs(np.asarray(later.v)).max() < 1e-12


def test_vertical_stack_stays_at_rest():
    n = 5
    # the pair below sphere i carries the weight of spheres i..n-1
    overlaps = (n - np.arange(n)) * M * G / K
    z = np.cumsum(np.where(np.arange(n) == 0, R - overlaps, 2 * R - overlaps))
    x0 = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    scene = jaxrot.Scene(np.full(n, R), np.full(n, M), walls=[FLOOR], gravity=[0, 0, -G], dt=DT)
    state = scene.init(x0, params=PARAMS)
    np.testing.assert_allclose(np.asarray(state.force), 0.0, atol=1e-9)  # in equilibrium from the start
    state = jaxrot.run(scene, state, PARAMS, 5000)
    np.testing.assert_allclose(np.asarray(state.x), x0, atol=1e-12)
    assert np.abs(np.asarray(state.v)).max() < 1e-10
    assert np.abs(np.asarray(state.omega)).max() < 1e-12
