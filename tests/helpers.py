"""Closed forms and measurements shared by the physics tests."""

import math

import numpy as np

import jaxrot


def damped_impact(k, gamma, m_eff, clamp):
    """Exact restitution and contact duration of a spring-dashpot impact.

    During contact the overlap obeys m d'' + gamma d' + k d = 0 with d(0) = 0,
    d'(0) = v0, so d = v0/w_d exp(-b t) sin(w_d t), b = gamma/(2m), w_d^2 = k/m - b^2.
    Unclamped, the contact ends at d = 0: t_c = pi / w_d, e = exp(-b t_c).
    Clamped, it ends when k d + gamma d' = 0, i.e. tan(w_d t) = -2 b w_d / (w_d^2 - b^2):
    w_d t_c = pi - atan2(2 b w_d, w_d^2 - b^2), and e = -d'(t_c)/v0 =
    -exp(-b t_c) (cos(w_d t_c) - b/w_d sin(w_d t_c)).
    """
    b = gamma / (2 * m_eff)
    w_d = math.sqrt(k / m_eff - b * b)
    if not clamp:
        t_c = math.pi / w_d
        return math.exp(-b * t_c), t_c
    t_c = (math.pi - math.atan2(2 * b * w_d, w_d * w_d - b * b)) / w_d
    e = -math.exp(-b * t_c) * (math.cos(w_d * t_c) - b / w_d * math.sin(w_d * t_c))
    return e, t_c


def crossing_time(t, g):
    """Times where the sampled g(t) changes sign, by linear interpolation."""
    s = np.sign(g)
    i = np.flatnonzero(s[:-1] * s[1:] < 0)
    return t[i] - g[i] * (t[i + 1] - t[i]) / (g[i + 1] - g[i])


def head_on(dt, k, gamma, clamp, v0=1.0, box=None, offset=(0.0, 0.0, 0.0), dtype=np.float64, **scene_kw):
    """Two unit-mass spheres of radius 0.5 hitting head on along x at relative speed v0.

    Returns (restitution, contact duration, trajectory, scene).
    """
    radius, m = 0.5, 1.0
    m_eff = m / 2
    _, t_c = damped_impact(k, gamma, m_eff, clamp)
    # contact begins about half a contact duration after the start, 0.3 dt off the
    # step grid, so that no step lands on the touching point within roundoff
    gap0 = v0 * (0.5 * t_c + 0.3 * dt)
    scene = jaxrot.Scene(np.full(2, radius), np.full(2, m), box=box, dt=dt, clamp_normal=clamp, **scene_kw)
    params = jaxrot.ContactParams(k_n=k, gamma_n=gamma)
    x = np.array([[0.0, 0, 0], [2 * radius + gap0, 0, 0]]) + np.asarray(offset)
    v = np.array([[v0 / 2, 0, 0], [-v0 / 2, 0, 0]])
    state = scene.init(x.astype(dtype), v.astype(dtype), params=params)
    n = int(round(2.5 * t_c / dt))
    n -= n % 10
    _, traj = jaxrot.run(scene, state, params, n, record_every=1)
    t = np.asarray(traj.step) * dt
    d = np.asarray(traj.x[:, 1] - traj.x[:, 0], float)
    if box is not None:
        d -= np.asarray(box) * np.round(d / np.asarray(box))
    overlap = 2 * radius - np.linalg.norm(d, axis=1)
    v_rel = np.asarray(traj.v[:, 1, 0] - traj.v[:, 0, 0], float)
    start = crossing_time(t, overlap)[0]
    if clamp:
        # contact force k d + gamma d', with d' = -(relative normal velocity)
        end = crossing_time(t, k * overlap - gamma * v_rel)
        end = end[end > start][0]
    else:
        end = crossing_time(t, overlap)[1]
    return v_rel[-1] / v0, end - start, traj, scene


def scene_file(contact):
    """A small scene file (8 spheres, 100 steps) whose [contact] table holds the lines `contact`."""
    return f"""
[spheres]
count = 8
radius = 0.5
[contact]
{contact}
[time]
dt = 1e-4
steps = 100
[output]
every = 100
checkpoint_every = 100
"""
