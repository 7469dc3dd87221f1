"""Wall primitives and moving walls (jaxrot.walls): geometry, kinematics, closed forms, gradients, refusals.

LAMMPS agreement (zcylinder, wiggle, shear, a rotating cylinder region) is
benchmarks/peer/compare_walls.py -> benchmarks/results/lammps_walls.md.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from helpers import crossing_time
from jaxrot import io, quaternion, walls
from jaxrot.walls import Cylinder, Plane, Prescribed, Revolution, Rigid, SphereWall, TriangleMesh, Wiggle

LECTURE = jaxrot.ContactParams(k_n=1e5, gamma_n=20.0, gamma_t=50.0, mu=0.3)


def _rotation_matrix(phi):
    return np.asarray(quaternion.rotate(walls.motion.rotation(jnp.asarray(phi))[None], jnp.eye(3))).T


def test_each_primitive_s_distance_normal_and_moved_pose():
    """Distances and normals against closed forms; a moving wall at time t is the still wall built at its pose,
    and its velocity at the contact point is the time derivative of the wall's material point there."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 3, (50, 3))
    a, e = np.array([0.3, -0.2, 0.1]), np.array([1.0, 2.0, 2.0]) / 3
    cases = [
        (Plane(a, e), lambda y: ((y - a) @ e, np.broadcast_to(e, y.shape))),
        (Cylinder(a, e, 2.0), None), (Cylinder(a, e, 2.0, inside=False), None),
        (SphereWall(a, 2.5), None), (SphereWall(a, 1.0, inside=False), None),
    ]
    for wall, exact in cases:
        n, d, _, _, _ = walls.surfaces((wall,), jnp.asarray(x))
        n, d = np.stack([np.asarray(c)[:, 0] for c in n], 1), np.asarray(d)[:, 0]
        if exact is None:
            r = x - a
            if wall.kind == "cylinder":
                r = r - np.outer(r @ e, e)
            rho = np.linalg.norm(r, axis=1)
            sign = -1 if wall.inside else 1
            exact_d, exact_n = sign * (rho - wall.radius), sign * r / rho[:, None]
        else:
            exact_d, exact_n = exact(x)
        assert np.max(np.abs(d - exact_d)) < 1e-14 and np.max(np.abs(n - exact_n)) < 1e-14
        # the surface point x - d n lies on the wall (distance 0 there)
        _, d0, _, _, _ = walls.surfaces((wall,), jnp.asarray(x - d[:, None] * n))
        assert np.max(np.abs(np.asarray(d0))) < 1e-13

    V, W, c, t = np.array([0.4, -0.1, 0.3]), np.array([0.5, 1.2, -0.7]), np.array([1.0, 0.5, -0.5]), 0.8
    R, shift = _rotation_matrix(W * t), V * t
    posed = lambda p: c + shift + R @ (p - c)  # noqa: E731
    profile = [(-1.0, 0.0), (-1.0, 2.0), (1.5, 1.0)]
    moving = [Plane(a, e, motion=Rigid(V, W, c)), Cylinder(a, e, 2.0, motion=Rigid(V, W, c)),
              SphereWall(a, 1.0, inside=False, motion=Rigid(V, W, c)), Revolution(a, e, profile, motion=Rigid(V, W, c))]
    still = [Plane(posed(a), R @ e), Cylinder(posed(a), R @ e, 2.0), SphereWall(posed(a), 1.0, inside=False),
             Revolution(posed(a), R @ e, profile)]
    for m, s in zip(moving, still):
        n_m, d_m, _, v_m, w_m = walls.surfaces((m,), jnp.asarray(x), t=t)
        n_s, d_s, _, _, _ = walls.surfaces((s,), jnp.asarray(x))
        assert np.max(np.abs(np.asarray(d_m) - np.asarray(d_s))) < 1e-13
        # the normals: measured up to 2.1e-15 (XLA's default), 5.7e-13 (its backend at level 0, the tests'), the
        # revolution's: a difference of poses of 1e-16 grows by the inverse distance to its axis
        assert max(np.max(np.abs(np.asarray(p) - np.asarray(q))) for p, q in zip(n_m, n_s)) < 2e-12
        assert np.allclose([np.asarray(w)[0, 0] for w in w_m], W, rtol=0, atol=1e-14)
        # the material point under the contact point, carried by the pose: its velocity by central differences
        n_m, d_m = np.stack([np.asarray(q)[:, 0] for q in n_m], 1), np.asarray(d_m)[:, 0]
        p = c[:, None] + R.T @ ((x - d_m[:, None] * n_m) - c - shift).T  # (3, N) in the still frame
        h = 1e-5
        carried = lambda s_: (c[:, None] + (V * s_)[:, None] + _rotation_matrix(W * s_) @ (p - c[:, None])).T  # noqa
        fd = (carried(t + h) - carried(t - h)) / (2 * h)
        near = d_m < 100  # (a Revolution's column dropped by its ownership rule is far away)
        assert np.max(np.abs(np.stack([np.asarray(q)[:, 0] for q in v_m], 1) - fd)[near]) < 1e-8 and near.sum() > 10
    # a mesh's columns are its candidates, in another order once moved: the touches compared as sets
    box = TriangleMesh.box(a - 1, a + [1.0, 1.5, 2.0], reach=8.0)
    moved = TriangleMesh(np.array([posed(p) for p in box.vertices]), box.faces, reach=8.0)
    carried = dataclasses.replace(box, motion=Rigid(V, W, c))
    d_m = np.sort(np.asarray(jax.jit(lambda y: walls.surfaces((carried,), y, t=t)[1])(jnp.asarray(x))), axis=1)
    d_s = np.sort(np.asarray(jax.jit(lambda y: walls.surfaces((moved,), y)[1])(jnp.asarray(x))), axis=1)
    assert np.max(np.abs(np.where(d_s < 100, d_m - d_s, 0))) < 1e-13 and np.all((d_m < 100) == (d_s < 100))
    # a motion that starts late: still until then, then carried by V (t - start)
    late = Rigid(V, W, c, start=0.5)
    for when, tau in ((0.3, 0.0), (0.8, 0.3)):
        d, rot, v, omega = (np.asarray(q) for q in late.frame(jnp.asarray(when), late.args))
        assert np.allclose(d, V * tau, atol=1e-15) and np.allclose(rot, _rotation_matrix(W * tau), atol=1e-15)
        assert np.allclose(v, V * (tau > 0), atol=1e-15) and np.allclose(omega, W * (tau > 0), atol=1e-14)
    # and one that stops: carried by V (t - start) until stop, then still where it got to
    closing = Rigid(V, W, c, start=0.5, stop=1.0)
    for when, tau in ((0.3, 0.0), (0.8, 0.3), (1.4, 0.5)):
        d, rot, v, omega = (np.asarray(q) for q in closing.frame(jnp.asarray(when), closing.args))
        moving = 0.5 < when < 1.0
        assert np.allclose(d, V * tau, atol=1e-15) and np.allclose(rot, _rotation_matrix(W * tau), atol=1e-15)
        assert np.allclose(v, V * moving, atol=1e-15) and np.allclose(omega, W * moving, atol=1e-14)
    with pytest.raises(ValueError, match="Rigid start"):
        Rigid(V, start=-1.0)
    with pytest.raises(ValueError, match="Rigid stop"):
        Rigid(V, start=1.0, stop=0.5)


def _one_sphere(walls_, gravity, params=LECTURE, dt=2e-5, law=None, **kw):
    return jaxrot.Scene(np.full(1, 0.5), np.ones(1), walls=walls_, gravity=gravity, dt=dt, law=law, **kw)


def test_a_sphere_dropped_on_a_conveyor_rolls_at_two_sevenths_of_its_speed():
    """A sphere at rest put on a floor sliding at V (LAMMPS' shear; Rigid(velocity)) slips, then rolls: angular
    momentum about the contact point is conserved, so it ends at v = 2/7 V with its contact point moving at V.
    d v / d V = 2/7 by AD through the run (10000 steps), and by finite differences."""
    V = 1.0
    scene = _one_sphere([Plane((0, 0, 0), (0, 0, 1), motion=Rigid(velocity=(V, 0, 0)))], (0, 0, -9.81))
    state = scene.init(np.array([[0, 0, 0.5 - 9.81 / 1e5]]), params=LECTURE)
    assert state.walls[0]["velocity"].tolist() == [V, 0, 0]
    end = jaxrot.run(scene, state, LECTURE, 10000)  # rolling from t = 2/7 V / (mu g) = 0.1 (4900 steps) on
    v, w = np.asarray(end.v[0]), np.asarray(end.omega[0])
    assert abs(v[0] - 2 / 7 * V) < 1e-9 and abs(v[1]) < 1e-12  # measured 1e-12
    assert abs((v[0] - 0.5 * w[1]) - V) < 1e-9  # the contact point moves with the belt

    def final_speed(speed):
        moved = state.replace(walls=({"velocity": jnp.array([1.0, 0, 0]) * speed,
                                      "angular_velocity": jnp.zeros(3)},))
        return jaxrot.rollout(scene, moved, LECTURE, 10000).v[0, 0]

    g = jax.grad(final_speed)(V)
    fd = (final_speed(V + 1e-4) - final_speed(V - 1e-4)) / 2e-4
    assert abs(g - 2 / 7) < 1e-8 and abs(fd - 2 / 7) < 1e-8


def test_the_walls_take_what_the_spheres_put_on_them():
    """jaxrot.wall_forces: a sphere on a conveyor (the floor slides at V) puts its weight and, while it slips,
    Coulomb's mu m g against the belt's motion on it; once it rolls, no tangential force. A sphere pressed
    into a corner of a box by gravity along (1, 1, -1) loads each of three walls with its own component of
    m g, the others with nothing; walls that touch nothing, and a scene without walls, take zero."""
    m, g = 1.0, 9.81
    belt = Plane((0, 0, 0), (0, 0, 1), motion=Rigid(velocity=(1.0, 0, 0)))
    scene = _one_sphere([belt, Plane((0, 0, 5.0), (0, 0, -1))], (0, 0, -g))
    state = scene.init(np.array([[0, 0, 0.5 - g / 1e5]]), params=LECTURE)
    slipping = jaxrot.run(scene, state, LECTURE, 2000)  # slips until t = 2/7 V / (mu g) = 0.1 (4900 steps)
    rolling = jaxrot.run(scene, slipping, LECTURE, 8000)
    f_slip = np.asarray(jaxrot.wall_forces(scene, slipping, LECTURE))
    f_roll = np.asarray(jaxrot.wall_forces(scene, rolling, LECTURE))
    assert f_slip.shape == (2, 3) and np.all(f_slip[1] == 0) and np.all(f_roll[1] == 0)
    # the sphere starts at its static overlap, so the landing is at rest
    np.testing.assert_allclose(f_slip[0], [-LECTURE.mu * m * g, 0, -m * g], rtol=0, atol=1e-9)
    # rolling: the viscous friction of the residual slip, gamma_t |v_t| (measured 1.6e-8: 3e-10 of slip)
    np.testing.assert_allclose(f_roll[0], [0, 0, -m * g], rtol=0, atol=1e-7)
    # jit and a batch of states give the same
    np.testing.assert_allclose(np.asarray(jax.jit(jaxrot.wall_forces, static_argnums=0)(scene, slipping, LECTURE)),
                               f_slip, rtol=1e-14, atol=1e-14)

    gravity = np.array([1.0, 1.0, -1.0]) * g / math.sqrt(3)
    box = jaxrot.box_walls((0, 0, 0), (4, 4, 4))
    corner = _one_sphere(box, tuple(gravity), dt=1e-4)
    start = corner.init(np.array([[3.4, 3.4, 0.6]]), params=LECTURE)  # 0.1 from each of three walls
    settled = jaxrot.run(corner, start, LECTURE, 30000)  # it lands, bounces and rests (damping time 0.1)
    loads = np.asarray(jaxrot.wall_forces(corner, settled, LECTURE))
    np.testing.assert_allclose(loads.sum(axis=0), m * gravity, rtol=0, atol=1e-9)  # measured 0 and 3e-11 (at rest)
    for wall, load in zip(box, loads):  # the normal part of m g on each wall it pushes against, nothing along it
        n = np.asarray(wall.normal)
        expected = m * min(n @ gravity, 0.0) * n
        np.testing.assert_allclose(load, expected, rtol=0, atol=1e-9)
    free = jaxrot.Scene(np.full(1, 0.5), np.ones(1), dt=2e-5)
    assert jaxrot.wall_forces(free, free.init(np.zeros((1, 3)), params=LECTURE), LECTURE).shape == (0, 3)


def test_a_sphere_on_a_wiggling_floor_follows_it():
    """LAMMPS' wiggle, d = A (1 - cos w t): below A w^2 = g a resting sphere rides the floor, its overlap
    the quasi-static m (g + d'') / k_n (measured 1.2e-7 off once the landing has rung down)."""
    A, period = 0.01, 0.5
    scene = _one_sphere([Plane((0, 0, 0), (0, 0, 1), motion=Wiggle((0, 0, A), period))], (0, 0, -9.81))
    state = scene.init(np.array([[0, 0, 0.5 - 9.81 / 1e5]]), params=LECTURE)
    _, traj = jaxrot.run(scene, state, LECTURE, 50000, record_every=100)
    t = np.asarray(traj.step) * scene.dt
    w = 2 * math.pi / period
    z_floor, a_floor = A * (1 - np.cos(w * t)), A * w * w * np.cos(w * t)
    err = np.asarray(traj.x[:, 0, 2]) - (z_floor + 0.5 - (9.81 + a_floor) / 1e5)
    assert np.max(np.abs(err[len(err) // 2:])) < 3e-7


def test_a_sphere_turning_with_a_drum_feels_no_friction_and_no_rolling_resistance():
    """A sphere carried round by a turning drum without gravity, spinning with it (omega = Omega) and pressed
    on by k_n delta = m Omega^2 (R_d - R + delta): its surface moves with the wall's, so neither friction nor a
    rolling or twisting spring acts (the relative spin omega - Omega is zero), and after a turn it is back where
    it started at the same spin (to velocity Verlet's second-order phase error); a still drum brakes it."""
    law, params = jaxrot.laws.from_lammps(
        "hooke 1e5 0 tangential linear_history 5e4 0 0.5 rolling sds 500 0 0.3 twisting sds 100 0 0.3")
    R_d, W = 2.0, 2.0
    drum = Cylinder((0, 0, 0), (0, 0, 1), R_d, motion=Rigid(angular_velocity=(0, 0, W)))
    # contact_point arms: the sphere's contact point is on the drum's surface (with R_i, LAMMPS' arm, it is
    # delta beyond it, and a spring winds up at W delta)
    scene = _one_sphere([drum], None, law=law, dt=1e-4, contact_arm="contact_point")
    # the overlap delta of the circular orbit: k delta = m W^2 (R_d - R + delta)
    delta = W**2 * (R_d - 0.5) / (1e5 - W**2)
    r = R_d - 0.5 + delta
    x0, v0, w0 = np.array([[r, 0, 0]]), np.array([[0, W * r, 0]]), np.array([[0, 0, W]])
    state = scene.init(x0, v0, w0, params=params)
    turn = int(round(2 * math.pi / W / scene.dt))
    end = jaxrot.run(scene, state, params, turn)
    t = turn * scene.dt
    expected = r * np.array([math.cos(W * t), math.sin(W * t), 0])
    # measured 8.5e-8 r and 6.6e-9 at dt = 1e-4, a quarter of it at dt / 2: velocity Verlet's phase error
    assert np.max(np.abs(np.asarray(end.x[0]) - expected)) < 1.3e-7 * r
    assert np.max(np.abs(np.asarray(end.omega[0]) - w0[0])) < 1e-8
    still = _one_sphere([Cylinder((0, 0, 0), (0, 0, 1), R_d)], None, law=law, dt=1e-4, contact_arm="contact_point")
    braked = jaxrot.run(still, still.init(x0, v0, w0, params=params), params, turn)
    assert np.linalg.norm(np.asarray(braked.v[0])) < 0.9 * W * r


def test_hertz_against_a_spherical_wall_has_its_curvature_in_the_effective_radius():
    """A sphere hitting a spherical wall head on, inside and outside: Hertz's duration 2.87 (m^2 / (R* E*^2 v))^(1/5)
    and largest overlap (15 m v^2 / (16 E* sqrt(R*)))^(2/5) with 1/R* = 1/R -+ 1/r_s
    (`SphereWall.curvature_radius`). Measured at t_c/200: duration 1.24e-5 off (5.0e-5 at t_c/100: second
    order), overlap 7.8e-6; the rebound elastic to 7.5e-7."""
    law, params = jaxrot.laws.from_lammps("hertz 1e5 0 tangential linear_nohistory 0 0")
    r_s, R, v, e_star = 2.0, 0.5, 1.0, 0.75e5  # LAMMPS' hertz: F = k_n sqrt(R* delta) delta, k_n = 4/3 E*
    for inside in (True, False):
        r_eff = R * r_s / (r_s - R) if inside else R * r_s / (r_s + R)
        t_c = 2.868265 * (1.0 / (r_eff * e_star**2 * v)) ** 0.2
        overlap_max = (15 * v**2 / (16 * e_star * math.sqrt(r_eff))) ** 0.4
        scene = _one_sphere([SphereWall((0, 0, 0), r_s, inside=inside)], None, law=law, dt=t_c / 200)
        gap = (0.3 * t_c + 0.37 * scene.dt) * v  # contact starts off the step grid
        side = 1 if inside else -1
        state = scene.init(np.array([[r_s - side * (R + gap), 0, 0]]), np.array([[side * v, 0, 0]]), params=params)
        _, traj = jaxrot.run(scene, state, params, int(round(1.5 * t_c / scene.dt)), record_every=1)
        overlap = side * (np.asarray(traj.x[:, 0, 0]) - r_s) + R
        start, end = crossing_time(np.asarray(traj.step) * scene.dt, overlap)
        assert abs((end - start) / t_c - 1) < 2e-5
        assert abs(overlap.max() / overlap_max - 1) < 1.5e-5
        assert abs(float(traj.v[-1, 0, 0]) + side * v) < 1.5e-6


def test_moving_walls_in_checkpoints_ensembles_and_scene_checks(tmp_path):
    """state.walls survives a checkpoint; a vmap over drum speeds equals its members; refusals name the fix."""
    drum = Cylinder((0, 0, 0), (0, 0, 1), 2.0, motion=Rigid(angular_velocity=(0, 0, 1.0)))
    scene = _one_sphere([drum], (0, -9.81, 0))
    state = scene.init(np.array([[0, -1.5 + 9.81 / 1e5, 0]]), params=LECTURE)
    state = state.replace(walls=({"velocity": jnp.zeros(3), "angular_velocity": jnp.array([0, 0, 2.0])},))
    state = jaxrot.run(scene, state, LECTURE, 200)
    io.save_checkpoint(tmp_path / "c.npz", scene, state, LECTURE)
    loaded, _ = io.load_checkpoint(tmp_path / "c.npz", scene)
    assert float(loaded.walls[0]["angular_velocity"][2]) == 2.0
    a = jaxrot.run(scene, loaded, LECTURE, 300)
    b = jaxrot.run(scene, state, LECTURE, 300)
    assert np.array_equal(np.asarray(a.x), np.asarray(b.x))

    speeds = jnp.array([0.005, 0.01, 0.02])  # slow enough for viscous friction (below mu N): spins by speed
    step = jaxrot.make_step(scene)

    def spin(speed):
        s = state.replace(walls=({"velocity": jnp.zeros(3), "angular_velocity": jnp.array([0, 0, 1.0]) * speed},))
        return jax.lax.fori_loop(0, 100, lambda i, s: step(s, LECTURE), s).omega[0, 2]

    batched = jax.vmap(spin)(speeds)
    loop = np.array([spin(s) for s in speeds])
    assert np.ptp(loop) > 0.5 * loop.max()
    assert np.allclose(np.asarray(batched), loop, rtol=1e-12, atol=0)

    with pytest.raises(ValueError, match="inside=False"):
        scene.init(np.array([[0, -3.0, 0]]), params=LECTURE)
    with pytest.raises(ValueError, match="Cylinder radius"):
        Cylinder((0, 0, 0), (0, 0, 1), -1.0)
    with pytest.raises(ValueError, match="Cylinder axis is zero"):
        Cylinder((0, 0, 0), (0, 0, 0), 1.0)
    with pytest.raises(ValueError, match="motion"):
        Plane((0, 0, 0), (0, 0, 1), motion=(1, 0, 0))
    with pytest.raises(ValueError, match="Wiggle period"):
        Wiggle((0, 0, 1), 0.0)
    with pytest.raises(ValueError, match=r"d \(3,\), q \(4,\)"):
        Prescribed(lambda t, a: (jnp.zeros(2), jnp.zeros(4)))
    with pytest.raises(ValueError, match="give jaxrot.Plane, Cylinder, SphereWall, Revolution or TriangleMesh"):
        jaxrot.Scene(np.ones(1), np.ones(1), walls=[(0, 0, 1)], dt=1e-3)
    with pytest.raises(ValueError, match=r"walls\[0\] and walls\[1\] are the same wall"):
        jaxrot.Scene(np.ones(1), np.ones(1), walls=[Cylinder((0, 0, 0), (0, 0, 1), 3.0)] * 2, dt=1e-3)
    with pytest.raises(ValueError, match="too small for the spheres inside it"):
        jaxrot.Scene(np.ones(1), np.ones(1), walls=[SphereWall((0, 0, 0), 0.9)], dt=1e-3)
    with pytest.raises(ValueError, match="profile is closed"):
        Revolution((0, 0, 0), (0, 0, 1), [(0, 1), (1, 1), (0, 1)])
    with pytest.raises(ValueError, match="lies on the axis"):
        Revolution((0, 0, 0), (0, 0, 1), [(0, 0), (1, 0), (1, 1)])


def test_a_prescribed_pose_is_a_rigid_motion_when_it_says_so():
    """Prescribed(pose) with the pose of Rigid moves a floor exactly as Rigid does (velocities by forward mode)."""
    def pose(t, a):
        return a["v"] * t, walls.motion.rotation(a["w"] * t)

    args = {"v": np.array([0.3, 0.0, 0.0]), "w": np.array([0.0, 0.0, 0.2])}
    floors = [Plane((0, 0, 0), (0, 0, 1), motion=Prescribed(pose, args)),
              Plane((0, 0, 0), (0, 0, 1), motion=Rigid(args["v"], args["w"]))]
    out = []
    for floor in floors:
        scene = _one_sphere([floor], (0, 0, -9.81))
        state = scene.init(np.array([[0.2, 0.1, 0.5 - 9.81 / 1e5]]), params=LECTURE)
        out.append(np.asarray(jaxrot.run(scene, state, LECTURE, 2000).x))
    assert np.max(np.abs(out[0] - out[1])) < 1e-14


def test_walls_and_their_motions_in_a_scene_file(tmp_path):
    """[[cylinders]], [[sphere_walls]] and a plane's motion in a scene file; a bad motion names the kinds."""
    from helpers import scene_file

    from jaxrot import config

    text = scene_file("k_n = 1e5\ngamma_n = 1.0") + """
[[planes]]
point = [0.0, 0.0, -1.0]
normal = [0.0, 0.0, 1.0]
motion = { kind = "rigid", velocity = [1.0, 0.0, 0.0] }
[[cylinders]]
point = [1.1, 1.1, 0.0]
axis = [0.0, 0.0, 1.0]
radius = 3.0
motion = { kind = "rigid", angular_velocity = [0.0, 0.0, 2.0], center = [1.1, 1.1, 0.0] }
[[sphere_walls]]
center = [1.1, 1.1, 1.0]
radius = 20.0
motion = { kind = "wiggle", amplitude = [0.0, 0.0, 0.1], period = 0.5 }
"""
    path = tmp_path / "scene.toml"
    path.write_text(text)
    scene, x, v, params = config.build(config.load(path), tmp_path, path)
    plane, cylinder, ball = scene.walls
    assert plane.motion.velocity.tolist() == [1.0, 0, 0] and cylinder.radius == 3.0 and cylinder.inside
    assert cylinder.motion.angular_velocity.tolist() == [0, 0, 2.0] and ball.motion.period == 0.5
    state = scene.init(x, v, params=params)
    assert float(state.walls[2]["angular_frequency"]) == 2 * math.pi / 0.5
    path.write_text(text.replace('kind = "wiggle"', 'kind = "shake"'))
    with pytest.raises(ValueError, match=r"'sphere_walls\[0\].motion'.*expected tags: 'rigid', 'wiggle'"):
        config.load(path)


def test_trajectories_draw_moving_walls_where_they_are(tmp_path):
    """write_frames writes walls_<step>.vtu beside each .vtu frame when walls move, listed in trajectory.pvd:
    a conveyor's quad on its plane, a drum's tube at its radius, turned by Omega t."""
    import meshio

    floor = Plane((0, 0, -1.0), (0, 0, 1), motion=Rigid(velocity=(0, 0, 0.5)))
    drum = Cylinder((0, 0, 0), (0, 0, 1), 2.0, motion=Rigid(angular_velocity=(0, 0, 1.0)))
    scene = _one_sphere([floor, drum], None, dt=5e-4)
    state = scene.init(np.array([[0.0, 0.0, 0.0]]), params=LECTURE)
    _, traj = jaxrot.run(scene, state, LECTURE, 20, record_every=10)
    io.write_frames(tmp_path, scene, traj, formats=("vtk",))
    assert 'part="1" file="walls_000000020.vtu"' in (tmp_path / io.PVD_NAME).read_text()
    mesh = meshio.read(tmp_path / "walls_000000020.vtu")
    p, wall = mesh.points, mesh.cell_data["wall"][0]
    quads = mesh.cells[0].data
    on_floor = np.unique(quads[wall == 0])
    assert np.allclose(p[on_floor, 2], -1.0 + 0.5 * 20 * scene.dt, atol=1e-12)
    on_drum = np.unique(quads[wall == 1])
    assert np.allclose(np.hypot(p[on_drum, 0], p[on_drum, 1]), 2.0, atol=1e-12)
    before = meshio.read(tmp_path / "walls_000000010.vtu").points[on_drum]
    angle = np.arctan2(p[on_drum, 1], p[on_drum, 0]) - np.arctan2(before[:, 1], before[:, 0])
    assert np.allclose(np.mod(angle, 2 * np.pi), 10 * scene.dt * 1.0, atol=1e-12)


def _forces(walls_, x, law=None, params=LECTURE, gravity=None):
    """Force and torque on one sphere of radius 0.5 at x, against walls_ (t = 0)."""
    scene = _one_sphere(walls_, gravity, law=law, dt=1e-4)
    state = scene.init(np.array([x], float), params=params)
    return np.asarray(state.force[0]), scene


def test_a_revolution_counts_each_touch_once_at_its_joins_and_twice_in_a_corner():
    """Revolution (a polyline profile turned about an axis): bands split at a straight join act as one band,
    to the last bits, even on the join; a convex rim is touched once, along the line to the rim; a sphere in a
    cup's corner touches floor and side both, as the two planes there would push."""
    axis = (0, 0, 1)
    k = LECTURE.k_n
    one = Revolution((0, 0, 0), axis, [(0.0, 1.0), (0.0, 3.0)])  # an annulus: a floor with a hole of radius 1
    split = Revolution((0, 0, 0), axis, [(0.0, 1.0), (0.0, 2.0), (0.0, 3.0)])
    for x in ([2.0, 0, 0.45], [1.7, 0.3, 0.48], [0, 1.5, 0.4]):  # on the join, near it, off it
        f_one, _ = _forces([one], x)
        f_split, _ = _forces([split], x)
        assert np.array_equal(f_one, f_split)
        assert np.allclose(f_one, [0, 0, k * (0.5 - x[2])], rtol=1e-14, atol=0)
    # the hole's rim: a sphere over the hole, its centre at rho = 0.8, z = 0.3, touches the rim circle only
    x = np.array([0.8, 0.0, 0.3])
    d = np.array([0.8 - 1.0, 0, 0.3])
    f, _ = _forces([split], x)
    assert np.allclose(f, k * (0.5 - np.linalg.norm(d)) * d / np.linalg.norm(d), rtol=1e-13, atol=1e-12)
    # a cup: floor disc and side; a sphere in the corner feels both, the same as from the two planes
    cup = Revolution.cylinder((0, 0, 0), axis, 2.0, 3.0, caps=("bottom",))
    x = [1.52, 0.0, 0.47]
    f, _ = _forces([cup], x)
    planes = [Plane((0, 0, 0), (0, 0, 1)), Plane((2.0, 0, 0), (-1, 0, 0))]
    f_planes, _ = _forces(planes, x)
    assert np.allclose(f, f_planes, rtol=1e-14, atol=1e-10)
    assert cup.columns == 2 and abs(f_planes[0]) > 1e3 and abs(f_planes[2]) > 1e3


def test_a_sphere_rolling_across_a_join_feels_one_band():
    """A sphere rolling round the inside of a cylinder across the join of two bands, under gravity into the
    wall and a history law, follows the one-band cylinder to roundoff: its tangential spring crosses the join
    (`walls.carry_history`; dropped there, the run parts by 2e-6); a cup's corner holds a sphere pushed
    into it, with the overlaps of the two reactions, m g_z / k_n and m g_rho / k_n."""
    law, params = jaxrot.laws.from_lammps("hooke 1e5 20 tangential linear_history 5e4 0.5 0.5 damping velocity")
    axis = (0, 0, 1)
    one = Revolution((0, 0, 0), axis, [(-5.0, 2.0), (5.0, 2.0)])
    split = Revolution((0, 0, 0), axis, [(-5.0, 2.0), (0.0, 2.0), (5.0, 2.0)])
    out = []
    for wall in (one, split):
        scene = _one_sphere([wall], (9.81, 0, 0), law=law, dt=5e-5)
        state = scene.init(np.array([[1.5, 0.0, -0.1]]), np.array([[0.0, 1.0, 1.0]]), params=params)
        out.append(jaxrot.run(scene, state, params, 4000))
    assert float(out[0].x[0, 2]) > 0.05  # it crossed z = 0 (the join)
    for name in ("x", "v", "omega"):
        assert np.max(np.abs(np.asarray(getattr(out[0], name)) - np.asarray(getattr(out[1], name)))) < 1e-12

    cup = Revolution.cylinder((0, 0, 0), axis, 2.0, 3.0, caps=("bottom",))
    g = np.array([6.0, 0.0, -8.0])
    damped = jaxrot.ContactParams(k_n=1e5, gamma_n=200.0, gamma_t=50.0, mu=0.3)
    scene = _one_sphere([cup], g, dt=5e-5)
    state = scene.init(np.array([[1.45, 0.0, 0.55]]), params=damped)
    x = np.asarray(jaxrot.run(scene, state, damped, 20000).x[0])
    assert abs((0.5 - x[2]) - 8.0 / damped.k_n) < 1e-9 and abs((x[0] - 1.5) - 6.0 / damped.k_n) < 1e-9


def test_curved_walls_in_hertz_float32_and_the_dt_check():
    """A Revolution band acts as the Cylinder it sweeps under Hertz (its curvature in R_eff, to roundoff); the dt
    check takes the stiffest wall, inside the drum (t_c ratio sqrt(R / R_eff) to a floor); a float32 drum stays
    float32 with float64 motion parameters put in; a drum given only its angular velocity turns about its axis."""
    law, params = jaxrot.laws.from_lammps("hertz/material 1e6 0.5 0.3 tangential mindlin NULL 1.0 0.5 damping tsuji")
    c, axis = np.array([3.0, 2.0, 0.0]), (0, 0, 1)
    x = c + [1.48, 0.3, 0.1]
    f_band, _ = _forces([Revolution(c, axis, [(-2.0, 2.0), (2.0, 2.0)])], x, law, params)
    f_cyl, scene = _forces([Cylinder(c, axis, 2.0)], x, law, params)
    assert np.allclose(f_band, f_cyl, rtol=1e-13, atol=1e-10) and np.linalg.norm(f_cyl) > 100
    _, flat = _forces([Plane((0, 0, -5.0), (0, 0, 1))], x, law, params)
    r_eff = 0.5 * 4.0 / (4.0 - 0.5)  # r_w = -2 r_c
    ratio = scene.shortest_contact_duration(params) / flat.shortest_contact_duration(params)
    assert abs(ratio - math.sqrt(0.5 / r_eff)) < 1e-12

    drum = Cylinder(c, axis, 2.0, motion=Rigid(angular_velocity=(0, 0, 1.0)))
    assert drum.motion.center.tolist() == c.tolist()
    scene = _one_sphere([drum], (0, -9.81, 0))
    state = scene.init(np.array([c + [0, -1.5, 0]], np.float32), params=LECTURE)
    state = state.replace(walls=({"velocity": np.zeros(3), "angular_velocity": np.array([0, 0, 2.0])},))
    end = jaxrot.run(scene, state, LECTURE, 100)
    assert end.x.dtype == end.force.dtype == end.omega.dtype == jnp.float32
    assert float(end.omega[0, 2]) > 0  # dragged the drum's way
    with pytest.raises(ValueError, match="State.walls has 2 entries for 1 walls"):
        jaxrot.run(scene, state.replace(walls=(None, None)), LECTURE, 10)
