"""LAMMPS' gran/hooke/history and gran/hertz/history (`jaxrot.laws.gran`) against closed forms.

(Against LAMMPS itself: benchmarks/peer/compare_laws.py, benchmarks/results/lammps_laws.md.)
"""

import math

import numpy as np
import pytest

import jaxrot
from jaxrot import laws


def _sticking_roll(steps_per_period):
    """A sphere resting on a floor (gravity balanced by the normal spring) is pushed sideways at v0:
    its contact sticks, and the tangential spring xi makes xi'' = -kt (1/m + R^2/I) xi, so
    v(t) = v0 - 2/7 v0 (1 - cos(w t)), w = sqrt(7 kt / (2 m)), around the rolling speed 5/7 v0."""
    law, params = laws.from_lammps("gran/hooke/history 1e5 NULL 0 NULL 0.5 0")
    m, radius, g, v0 = 1.0, 0.5, 10.0, 0.01
    w = math.sqrt(3.5 * params.kt / m)
    dt = 2 * math.pi / w / steps_per_period
    scene = jaxrot.Scene([radius], [m], walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], gravity=(0, 0, -g), dt=dt,
                         law=law, damping_velocity="half_step", orientation=None)
    rest = radius - m * g / params.kn  # the overlap that carries the weight
    state = scene.init(np.array([[0.0, 0.0, rest]]), np.array([[v0, 0.0, 0.0]]), params=params)
    _, frames = jaxrot.rollout(scene, state, params, steps_per_period, record_every=1)
    t = dt * np.arange(1, steps_per_period + 1)
    exact = v0 - 2 / 7 * v0 * (1 - np.cos(w * t))
    # the velocity at a frame is v(t); the spring's force at its peak is kt v0 / w < xmu m g: it sticks
    return np.max(np.abs(np.asarray(frames.v)[:, 0, 0] - exact)) / v0, float(params.kt * v0 / w)


def test_a_sticking_contact_oscillates_as_the_closed_form():
    (coarse, peak), (fine, _) = _sticking_roll(100), _sticking_roll(200)
    assert peak < 0.5 * 10.0  # below the cap xmu m g: the closed form applies
    # measured 2.3e-4 and 5.7e-5: second order in dt
    assert coarse < 4e-4 and fine < coarse / 3.5, (coarse, fine)


def _hertz_impact(steps):
    """Two equal spheres meet head-on at relative speed v (Hertz, undamped): largest overlap
    d = (15 m* v^2 / (16 E* sqrt(R*)))^(2/5), with E* = 3/4 kn (LAMMPS' kn is 4/3 E*), and contact
    duration 2 (d / v) int_0^1 (1 - s^(5/2))^(-1/2) ds = 2 sqrt(pi) G(7/5) / G(9/10) d / v, the
    2.87 (m*^2 / (R* E*^2 v))^(1/5) of the literature to its three digits."""
    law, params = laws.from_lammps("gran/hertz/history 1e6 NULL 0 NULL 0.5 1")
    radius, m, v = 0.5, 1.0, 1.0
    m_eff, r_eff, e_star = m / 2, radius / 2, 0.75 * params.kn
    overlap = (15 * m_eff * v**2 / (16 * e_star * math.sqrt(r_eff))) ** 0.4
    t_c = 2 * math.sqrt(math.pi) * math.gamma(1.4) / math.gamma(0.9) * overlap / v
    dt = t_c / steps
    scene = jaxrot.Scene([radius] * 2, [m] * 2, dt=dt, law=law, damping_velocity="half_step", orientation=None)
    x = np.array([[0.0, 0, 0], [2 * radius, 0, 0]])
    state = scene.init(x, np.array([[v / 2, 0, 0], [-v / 2, 0, 0]]), params=params)
    n = int(1.5 * steps)
    _, frames = jaxrot.rollout(scene, state, params, n, record_every=1)
    gap = np.asarray(frames.x)[:, 1, 0] - np.asarray(frames.x)[:, 0, 0]
    depth = 2 * radius - gap
    touching = np.flatnonzero(depth > 0)
    # the contact ends between the last touching frame and the next: interpolate the crossing
    k = touching[-1]
    end = (k + depth[k] / (depth[k] - depth[k + 1])) * dt + dt
    return abs(end / t_c - 1), abs(depth.max() / overlap - 1)


def test_hertz_contact_duration_and_overlap():
    (t_coarse, d_coarse), (t_fine, d_fine) = _hertz_impact(50), _hertz_impact(200)
    # measured: duration 2.1e-4 and 1.3e-5, overlap 2.0e-4 and 1.2e-5 (second order in dt); the
    # criterion of the literature is 0.5 %
    assert max(t_coarse, d_coarse) < 5e-3, (t_coarse, d_coarse)
    assert t_fine < t_coarse / 10 and d_fine < d_coarse / 10, (t_coarse, t_fine, d_coarse, d_fine)


def test_from_lammps_reads_lammps_meaning():
    law, p = laws.from_lammps("gran/hooke/history 2e5 NULL 50 NULL 0.5 1")
    assert law == laws.GranHistory("hooke") and (p.kt, p.gammat) == (2 / 7 * 2e5, 25.0)
    law, p = laws.from_lammps("gran/hertz/history 2e5 1e5 50 NULL 0.5 0 limit_damping")
    assert law.normal == "hertz" and law.limit_damping and (p.kt, p.gammat) == (1e5, 0.0)
    with pytest.raises(ValueError, match="takes kn kt gamman gammat xmu dampflag"):
        laws.from_lammps("gran/hooke/history 2e5 NULL 50")
    with pytest.raises(ValueError, match="one of"):
        laws.from_lammps("granular hertz/material 1e5 0.3 0.3")
    with pytest.raises(ValueError, match="GranParams.xmu = -0.5 is negative"):
        laws.from_lammps("gran/hooke/history 2e5 NULL 50 NULL -0.5 1")
