"""Whole scenes: a closed box, float32 runs, energy bookkeeping, the scene files, the heap angle."""

import pathlib

import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import config

PARAMS = jaxrot.ContactParams(k_n=1e4, gamma_n=5.0, gamma_t=2.0, mu=0.4)
DT = jaxrot.contact_duration(PARAMS, 0.5, 0.5) / 50


def box_of_spheres(n=27, seed=3, dtype=np.float64, **kw):
    rng = np.random.default_rng(seed)
    side = round(n ** (1 / 3))
    g = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = 1.0 + 1.3 * g + rng.uniform(-0.1, 0.1, g.shape)
    v = rng.normal(0, 2.0, g.shape)
    radius = rng.uniform(0.4, 0.5, n)
    upper = 2.0 + 1.3 * (side - 1)
    scene = jaxrot.Scene(radius, np.ones(n), walls=jaxrot.box_walls((0, 0, 0), (upper,) * 3), dt=DT, **kw)
    state = scene.init(x.astype(dtype), v.astype(dtype), omega=rng.normal(0, 1, g.shape).astype(dtype), params=PARAMS)
    return scene, state, upper


def test_closed_box_keeps_every_sphere_inside_and_only_loses_energy():
    scene, state, upper = box_of_spheres()
    energies = [float(jaxrot.energy(scene, state, PARAMS)["total"])]
    for _ in range(4):
        state = jaxrot.run(scene, state, PARAMS, 500)
        energies.append(float(jaxrot.energy(scene, state, PARAMS)["total"]))
    x = np.asarray(state.x)
    r = np.asarray(scene.radius)[:, None]
    assert np.all(x - r > -scene.max_overlap * r) and np.all(x + r < upper + scene.max_overlap * r)
    assert all(b < a for a, b in zip(energies, energies[1:]))  # damping and friction only dissipate
    assert energies[-1] < 0.9 * energies[0]


def test_float32_in_float32_out_and_close_to_float64():
    scene64, s64, _ = box_of_spheres()
    scene32, s32, _ = box_of_spheres(dtype=np.float32)
    assert s32.x.dtype == jnp.float32 and s32.force.dtype == jnp.float32
    s64 = jaxrot.run(scene64, s64, PARAMS, 200)
    s32 = jaxrot.run(scene32, s32, PARAMS, 200)
    for name in ("x", "v", "q", "omega", "force", "torque"):
        assert getattr(s32, name).dtype == jnp.float32, name
    # 200 steps of a gas (the spheres move up to 0.32): float32 stays within its roundoff, grown by
    # the collisions, of float64 (measured 2.2e-7; bound with a margin of ~9x)
    np.testing.assert_allclose(np.asarray(s32.x), np.asarray(s64.x), rtol=0, atol=2e-6)


def test_energy_budget_of_an_undamped_frictionless_gas_is_conserved():
    params = jaxrot.ContactParams(k_n=1e4)
    scene, state, _ = box_of_spheres(friction=False)
    state = scene.init(state.x, state.v, params=params)
    e0 = jaxrot.energy(scene, state, params)
    state = jaxrot.run(scene, state, params, 1000)
    e1 = jaxrot.energy(scene, state, params)
    assert float(e1["total"]) == pytest.approx(float(e0["total"]), rel=2e-4)
    assert e0["rotational"] == pytest.approx(float(e1["rotational"]), rel=1e-12)  # no torques


SCENE_FILES = sorted((pathlib.Path(jaxrot.__file__).parent / "scenes").glob("*.toml"))


@pytest.mark.parametrize("path", SCENE_FILES, ids=[p.name for p in SCENE_FILES])
def test_every_scene_file_builds_a_valid_start(path):
    # the scene files the notebooks and the command line run (tests/test_notebooks.py runs them): each builds,
    # its start passes the scene's checks (no sphere through a wall, inside its box), and its law's dt holds
    scene, x, v, params = config.build(config.load(path), path.parent, path)
    scene.check_params(params)
    scene.validated_start(x, v, active=config.start_active(config.load(path), scene.n))
    assert scene.dt > 0 and np.all(np.isfinite(np.asarray(x)))


@pytest.mark.parametrize("theta", [20.0, 30.0, 40.0])
def test_heap_angle_of_a_cone_of_spheres(theta):
    # spheres whose tops lie on a cone of slope theta (half of them buried below the surface), around an axis
    # through (3, -2, 5) along y: the fitted flank is the cone's. The ring's highest top sits up to a ring's
    # width times tan(theta) above its mid-ring surface, the same in every ring, so the slope is unbiased up
    # to the sampling of the rings: measured 0.62, 0.14, 1.48 deg off at 20, 30, 40 deg (bound 2.5)
    rng = np.random.default_rng(0)
    slope, peak, n = np.tan(np.radians(theta)), 8.0, 6000
    r, phi = peak / slope * np.sqrt(rng.uniform(size=n)), rng.uniform(0, 2 * np.pi, n)
    radius = rng.uniform(0.45, 0.5, n)
    top = peak - r * slope
    depth = rng.uniform(0, 3, n) * (rng.uniform(size=n) < 0.5)
    keep = top > 2 * radius
    x = np.stack([r * np.cos(phi), top - radius - depth, -r * np.sin(phi)], axis=1)[keep] + np.array([3.0, -2.0, 5.0])
    angle, error, sectors = jaxrot.heap_angle(x, radius[keep], center=(3.0, -2.0, 5.0), up=(0.0, 1.0, 0.0))
    assert abs(angle - theta) < 2.5 and sectors.shape == (8,) and 0 < error < 2.0
    with pytest.raises(ValueError, match="sector 0 has 0 rings"):  # a flat layer has no flank
        jaxrot.heap_angle(np.c_[rng.uniform(-5, 5, (200, 2)), np.full(200, 0.5)], 0.5)
    with pytest.raises(ValueError, match="bin_width = 0.0 must be > 0"):
        jaxrot.heap_angle(x, radius[keep], bin_width=0.0)
