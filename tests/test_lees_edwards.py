"""Lees-Edwards boundaries: the sliding images against the unwrapped motion they stand for, the list's
pairs against all pairs, a sheared bed's profile, derivatives, restarts and refusals."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import forces, lees_edwards
from jaxrot.laws import ContactParams

BOX = np.array([6.0, 5.0, 6.0])
PARAMS = ContactParams(k_n=2e4, gamma_n=20.0, mu=0.5, gamma_t=10.0)
LE = jaxrot.LeesEdwards(rate=0.4, flow="x", gradient="z")
SHEARED = jaxrot.Scene(np.full(2, 0.5), np.ones(2), box=BOX, dt=2e-4, lees_edwards=LE)  # two spheres
ADVANCE = jax.jit(lambda s, p: jaxrot.rollout(SHEARED, s, p, 100))  # 100 steps, shared by the tests


def _canonical(le, box, dt, step, x, v, dtype=np.float64):
    """Free-space positions and velocities (M, 3) as the Lees-Edwards box holds them at `step`: the boxes
    k = floor(x_g / L_g) up moved back by k (s, L_g) and k U, then every axis wrapped."""
    s = float(le.shift(box, dt, jnp.int32(step), dtype))
    u = le.velocity(box, dt, dtype)
    x, v = np.array(x, float), np.array(v, float)
    k = np.floor(x[:, le.gradient] / box[le.gradient])
    x[:, le.gradient] -= k * box[le.gradient]
    x[:, le.flow] -= k * s
    v[:, le.flow] -= k * u
    return np.mod(x, box), v


def _two_spheres(le):
    """A crossing the top face towards B's image, B near the bottom: (x, v, omega) in the box."""
    x = np.array([[2.0, 2.5, 5.6], [1.3, 2.3, 0.35]])
    v = np.array([[0.0, 0.1, 1.0], [0.3, 0.0, -0.5]])
    omega = np.array([[0.0, 2.0, 0.0], [1.0, 0.0, -1.0]])
    return x, v, omega


def test_a_collision_across_the_sliding_face_is_the_unwrapped_one():
    """Two spheres collide obliquely through the gradient face (B's image above moves at U along the flow):
    the same as the two in free space, B's image standing for B, to roundoff over 3000 steps."""
    le, sheared, dt = LE, SHEARED, SHEARED.dt
    free = jaxrot.Scene(np.full(2, 0.5), np.ones(2), dt=dt)
    x, v, omega = _two_spheres(le)
    u = le.velocity(BOX, dt, np.float64)
    assert u == pytest.approx(0.4 * 6.0, rel=1e-15)
    image = x.copy(), v.copy()
    image[0][1] += [0.0, 0.0, BOX[2]]
    image[1][1] += [u, 0.0, 0.0]
    a = sheared.init(jnp.asarray(x), jnp.asarray(v), jnp.asarray(omega), params=PARAMS)
    b = free.init(jnp.asarray(image[0]), jnp.asarray(image[1]), jnp.asarray(omega), params=PARAMS)
    closest, worst = np.inf, 0.0
    advance_free = jax.jit(lambda s: jaxrot.rollout(free, s, PARAMS, 100))
    for chunk in range(30):
        a, b = ADVANCE(a, PARAMS), advance_free(b)
        xb, vb = _canonical(le, BOX, dt, int(a.step), b.x, b.v)
        d = np.asarray(a.x) - xb
        d -= BOX * np.round(d / BOX)
        worst = max(worst, np.abs(d).max(), np.abs(np.asarray(a.v) - vb).max(),
                    np.abs(np.asarray(a.omega - b.omega)).max())
        closest = min(closest, float(np.linalg.norm(np.asarray(b.x[0] - b.x[1]))))
    assert int(a.error) == 0 and int(b.error) == 0
    # the same in float32: the slide's phase has 32 bits there
    f32 = sheared.init(*(jnp.asarray(a_, jnp.float32) for a_ in (x, v, omega)), params=PARAMS)
    for chunk in range(30):
        f32 = ADVANCE(f32, PARAMS)
    d32 = np.asarray(f32.x, float) - np.asarray(a.x)
    d32 -= BOX * np.round(d32 / BOX)
    assert f32.x.dtype == jnp.float32 and int(f32.error) == 0
    # measured 7.0e-7 (x) and 8.8e-7 (v) from float64 after the 3000 steps
    assert np.abs(d32).max() < 1e-5 and np.abs(np.asarray(f32.v, float) - np.asarray(a.v)).max() < 1e-5
    assert closest < 0.995  # they touched (the free pair's distance below 2 R; measured 0.990 at the samples)
    assert np.abs(np.asarray(a.omega)).max() > 0.1  # friction spun them
    # measured 5.0e-13 (positions, velocities and spins; the two codes round differently)
    assert worst < 5e-12


def test_the_lists_pairs_are_all_pairs_while_the_images_slide():
    """A loose packing of 90 spheres while the images slide fast along the flow (2.5 cells over the run):
    at every step the forces from the list equal those from all pairs (brute force between the slid
    images), so the slid cell rows and the rebuild rule miss nothing."""
    rng = np.random.default_rng(3)
    n = 90
    box = np.array([6.0, 5.0, 5.0])
    le = jaxrot.LeesEdwards(rate=-3.0, flow="x", gradient="y")
    # the law saw the half-step velocities, v - dt/2 F/m at the step's end (damping_velocity="half_step")
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=box, dt=5e-4, lees_edwards=le,
                         damping_velocity="half_step")
    x = _loose_packing(rng, n, box)
    state = scene.init(jnp.asarray(x), params=PARAMS)
    n_steps, every = 1200, 40
    step_fn = jax.jit(lambda s: jaxrot.rollout(scene, s, PARAMS, every))
    all_pairs = jnp.asarray(np.array([[j for j in range(n) if j != i] for i in range(n)], np.int32))

    @jax.jit
    def brute(s):
        d, offset, image_v = lees_edwards.pair_terms_now(scene, s.x, all_pairs, s.step)
        v = s.v - 0.5 * scene.dt * s.force / scene.mass[:, None]
        omega = s.omega - 0.5 * scene.dt * s.torque / scene.inertia[:, None]
        return forces.pair_sums(scene, d, v, omega, all_pairs, offset, PARAMS, blocks=False,
                                image_velocity=image_v)[0]

    worst, rebuilt, touching = 0.0, 0, 0
    for _ in range(n_steps // every):
        before = int(state.neighbors.built_at)
        state = step_fn(state)
        rebuilt += int(state.neighbors.built_at) != before
        f = np.asarray(state.force)
        touching = max(touching, int(np.sum(np.linalg.norm(f, axis=1) > 0)))
        worst = max(worst, np.abs(f - np.asarray(brute(state))).max() / np.abs(f).max())
    assert int(state.error) == 0
    slid = abs(le.velocity(box, scene.dt, np.float64)) * n_steps * scene.dt
    assert slid > 2.5 * (scene.cutoff + scene.skin)
    assert rebuilt >= 10 and touching > 10
    assert worst < 1e-12  # measured 4e-14 (the half-step velocities rebuilt from the step's end)


def _loose_packing(rng, n, box, r=0.5, gap=0.02):
    """n centres at least 2 r - gap apart in the box (random sequential addition, periodic)."""
    x = []
    while len(x) < n:
        p = rng.uniform(0, box)
        if all(np.linalg.norm((p - q) - box * np.round((p - q) / box)) > 2 * r - gap for q in x):
            x.append(p)
    return np.array(x)


def _sheared_gas(rate, dt, n_side=4, side=5.0, speed=1.0, law=None, dtype=jnp.float64):
    """n_side^3 spheres on a cubic lattice in a Lees-Edwards box, random velocities of `speed` on the
    shear's profile: (scene, state)."""
    rng = np.random.default_rng(11)
    n = n_side**3
    box = np.full(3, side)
    le = jaxrot.LeesEdwards(rate, flow="x", gradient="z")
    g = (np.arange(n_side) + 0.5) * side / n_side
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    x = x + rng.uniform(-0.05, 0.05, x.shape)
    v = speed * rng.normal(size=x.shape)
    v = v - v.mean(axis=0) + le.profile(x, box)
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=box, dt=dt, lees_edwards=le, law=law)
    return scene, jnp.asarray(x, dtype), jnp.asarray(v, dtype)


def _energy_balance(dt, n_steps):
    """(E'(T) - E'(0) + rate V int sigma_xz dt, rate V int sigma_xz dt) of an elastic, frictionless gas."""
    law = jaxrot.laws.SpringDashpotHaffWerner(friction=False)
    params = ContactParams(k_n=1e4, gamma_n=0.0, mu=0.0, gamma_t=0.0)
    scene, x, v = _sheared_gas(1.0, dt, law=law)
    le, box = scene.lees_edwards, scene.box
    volume = float(np.prod(box))
    state = scene.init(x, v, params=params)
    step = jaxrot.make_step(scene)

    def peculiar_energy(s):
        e = jaxrot.energy(scene, s, params)
        v_p = s.v[:, 0] - le.rate * (s.x[:, 2] - 0.5 * box[2])
        return e["elastic"] + 0.5 * jnp.sum(scene.mass * (v_p**2 + s.v[:, 1] ** 2 + s.v[:, 2] ** 2))

    @jax.jit
    def run(s):
        def body(s, _):
            s = step(s, params)
            return s, jaxrot.stress(scene, s, params)[2, 0]

        return jax.lax.scan(body, s, None, length=n_steps)

    sigma0 = jaxrot.stress(scene, state, params)[0, 2]
    end, sigma = run(state)
    assert int(end.error) == 0
    sigma = np.concatenate([[float(sigma0)], np.asarray(sigma)])
    work = le.rate * volume * float(np.sum(0.5 * (sigma[1:] + sigma[:-1])) * dt)  # trapezoid
    return float(peculiar_energy(end) - peculiar_energy(state)) + work, work


def test_a_sheared_elastic_gas_gains_the_boundaries_work():
    """Without damping and friction the energy relative to the shear's profile grows by what the sliding
    images put in: dE'/dt = -rate V sigma_zx exactly (the time integral by the trapezoid rule), to O(dt^2)."""
    t_end = 0.5
    coarse, work = _energy_balance(8e-4, int(round(t_end / 8e-4)))
    fine, _ = _energy_balance(4e-4, int(round(t_end / 4e-4)))
    # measured: work -12.26; balance -2.17e-2 at dt = 8e-4 and -4.7e-3 at 4e-4 (ratio 4.6: second order)
    assert work < -5.0  # the shear heats the gas (sigma_zx < 0)
    assert abs(fine) < 1e-3 * abs(work)
    assert abs(coarse / fine) > 3.5


def test_a_checkpoint_continues_bit_identically_and_a_scene_file_builds_the_shear(tmp_path):
    """Saved mid-run and restored (the list's images and the step it was built at), a sheared gas continues
    bit for bit; a scene file's lees_edwards table builds the same boundaries and starts on the profile."""
    from jaxrot import config, io

    params = ContactParams(k_n=1e4, gamma_n=5.0, mu=0.3, gamma_t=5.0)
    scene, x, v = _sheared_gas(2.0, 5e-4)
    start = scene.init(x, v, params=params)
    half = jaxrot.rollout(scene, start, params, 700)
    assert int(half.neighbors.built_at) > 0
    io.save_checkpoint(tmp_path / "c.npz", scene, half, params)
    restored, _ = io.load_checkpoint(tmp_path / "c.npz", scene, params)
    want = jaxrot.rollout(scene, half, params, 700)
    got = jaxrot.rollout(scene, restored, params, 700)
    assert int(want.neighbors.built_at) > int(half.neighbors.built_at)  # it rebuilt after the restart
    for name in ("x", "v", "omega", "force", "torque"):
        assert np.array_equal(np.asarray(getattr(got, name)), np.asarray(getattr(want, name))), name
    other = jaxrot.Scene(scene.radius, scene.mass, box=scene.box, dt=scene.dt,
                         lees_edwards=jaxrot.LeesEdwards(1.0, "x", "z"))
    with pytest.raises(io.CheckpointError, match="different scene"):
        io.load_checkpoint(tmp_path / "c.npz", other, params)

    raw = {"periodic": [6.0, 6.0, 6.0], "lees_edwards": {"rate": 0.5, "flow": "y", "gradient": "x"},
           "spheres": {"count": 27, "radius": 0.5, "density": 1.0},
           "contact": {"restitution": 0.8, "contact_time": 0.02}, "time": {"dt": 2e-4, "steps": 100}}
    scene, x, v, _ = config.build(config.validate(raw))
    assert scene.lees_edwards == jaxrot.LeesEdwards(0.5, "y", "x")
    assert np.allclose(np.asarray(v)[:, 1], 0.5 * (np.asarray(x)[:, 0] - 3.0))
    for bad, message in [({"lees_edwards": {"rate": 1.0}}, "periodic"),
                         ({"lees_edwards": {"rate": 1.0, "flow": "z", "gradient": "z"}}, "different axes"),
                         ({"lees_edwards": {"rate": float("inf")}}, "rate")]:
        wrong = {**raw, **bad}
        if "periodic" in message:
            wrong.pop("periodic")
        with pytest.raises(config.ConfigError, match=message):
            config.validate(wrong)


def test_jit_vmap_and_gradients_across_the_face():
    """The collision through the face: eager = jit, vmap over starts = the loop, and d v / d k_n by reverse
    mode = a converged central difference in mid-contact (the contact touches at about step 70 and lasts
    about 80: the lecture's damped force jumps to 0 where it opens, at a step that moves with k_n)."""
    scene = SHEARED
    x, v, omega = _two_spheres(LE)
    starts = [scene.init(jnp.asarray(x + [[0.0, 0.0, 0.0], [dx, 0.0, 0.0]]), jnp.asarray(v), jnp.asarray(omega),
                         params=PARAMS) for dx in (0.0, 0.1)]
    step = jaxrot.make_step(scene)
    eager = starts[0]
    with jax.disable_jit():
        for _ in range(5):
            eager = step(eager, PARAMS)
    jitted = starts[0]
    for _ in range(5):
        jitted = step(jitted, PARAMS)
    assert np.allclose(np.asarray(eager.x), np.asarray(jitted.x), rtol=0, atol=1e-14)

    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *starts)
    batched = jax.jit(jax.vmap(ADVANCE, in_axes=(0, None)))
    each = list(starts)
    for _ in range(20):  # 2000 steps
        batch = batched(batch, PARAMS)
        each = [ADVANCE(s, PARAMS) for s in each]
    for name in ("x", "v", "omega"):
        assert np.allclose(np.asarray(getattr(batch, name)), np.stack([getattr(s, name) for s in each]), rtol=0,
                           atol=1e-13), name

    def final_x(k_n):  # A's normal velocity at step 100, in mid-contact (A crosses the face at about 2000)
        return ADVANCE(starts[0], dataclasses.replace(PARAMS, k_n=k_n)).v[0, 2]

    ad = float(jax.grad(final_x)(PARAMS.k_n))
    fd = [(float(final_x(PARAMS.k_n + h)) - float(final_x(PARAMS.k_n - h))) / (2 * h) for h in (20.0, 10.0)]
    assert abs(ad) * PARAMS.k_n > 1e-2  # k_n d v / d k_n: measured -0.285
    assert abs(fd[1] - fd[0]) < 1e-6 * abs(ad)  # converged (measured 1e-9 relative)
    assert ad == pytest.approx(fd[1], rel=1e-6)


def test_refusals():
    le = jaxrot.LeesEdwards(1.0)
    with pytest.raises(ValueError, match="periodic box"):
        jaxrot.Scene(np.full(2, 0.5), np.ones(2), dt=1e-3, lees_edwards=le)
    with pytest.raises(ValueError, match="pair_kernel='cpu'"):
        jaxrot.Scene(np.full(2, 0.5), np.ones(2), box=BOX, dt=1e-3, lees_edwards=le, pair_kernel="cpu")
    with pytest.raises(ValueError, match="inserters"):
        jaxrot.Scene(np.full(2, 0.5), np.ones(2), box=BOX, dt=1e-3, lees_edwards=le,
                     inserters=[jaxrot.pool.Inserter(jaxrot.pool.Region([1, 1, 1], [4, 4, 4]), rate=1.0)])
    with pytest.raises(ValueError, match="different axes"):
        jaxrot.LeesEdwards(1.0, flow="x", gradient="x")
    with pytest.raises(ValueError, match="an axis"):
        jaxrot.LeesEdwards(1.0, flow="w")
    with pytest.raises(ValueError, match="finite"):
        jaxrot.LeesEdwards(float("nan"))
    with pytest.raises(ValueError, match="LeesEdwards"):
        jaxrot.Scene(np.full(2, 0.5), np.ones(2), box=BOX, dt=1e-3, lees_edwards=0.5)
    scene = jaxrot.Scene(np.full(2, 0.5), np.ones(2), box=BOX, dt=1e-3, lees_edwards=le)
    with pytest.raises(ValueError, match="step"):
        jaxrot.neighbors.update(scene, scene.init(jnp.asarray(_two_spheres(le)[0])).neighbors,
                                jnp.asarray(_two_spheres(le)[0]))


def test_the_stress_of_a_pressed_lattice_is_its_closed_form():
    """27 spheres of a simple cubic lattice pressed to spacing d < 2R in a periodic box: sigma_aa = N d k delta / V
    (six contacts each) plus sum m v_a^2 / V; sheared on the Lees-Edwards profile, the kinetic part is gone
    (relative to the flow) and the tangential dashpot of the pairs across the flow carries
    sigma_zx = -N gamma_t rate d^2 / V (branch along z, force along x); the other shear components vanish."""
    params = ContactParams(k_n=1e4, gamma_n=10.0, mu=0.5, gamma_t=10.0)
    d, n = 0.95, 27
    g = (np.arange(3) + 0.5) * d
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    box = np.full(3, 3 * d)
    volume = float(np.prod(box))
    pressed = n * d * params.k_n * (1.0 - d) / volume
    still = jaxrot.Scene(np.full(n, 0.5), np.full(n, 2.0), box=box, dt=1e-4)
    v = np.tile([0.3, 0.0, -0.1], (n, 1))
    sigma = np.asarray(jaxrot.stress(still, still.init(x, v), params))
    want = np.diag([pressed + n * 2.0 * 0.09 / volume, pressed, pressed + n * 2.0 * 0.01 / volume])
    want[0, 2] = want[2, 0] = -n * 2.0 * 0.03 / volume
    np.testing.assert_allclose(sigma, want, rtol=1e-12, atol=1e-12 * pressed)
    le = jaxrot.LeesEdwards(rate=1.0, flow="x", gradient="z")
    sheared = jaxrot.Scene(np.full(n, 0.5), np.full(n, 2.0), box=box, dt=1e-4, lees_edwards=le)
    sigma = np.asarray(jaxrot.stress(sheared, sheared.init(x, le.profile(x, box)), params))
    want = np.diag([pressed] * 3)
    want[2, 0] = -n * params.gamma_t * le.rate * d**2 / volume  # branch along the gradient, force along the flow
    np.testing.assert_allclose(sigma, want, rtol=1e-12, atol=1e-12 * pressed)
    with pytest.raises(ValueError, match="periodic box"):
        jaxrot.stress(jaxrot.Scene(np.full(2, 0.5), np.ones(2), dt=1e-4), jaxrot.Scene(
            np.full(2, 0.5), np.ones(2), dt=1e-4).init(np.array([[0.0, 0, 0], [2.0, 0, 0]])), params)
