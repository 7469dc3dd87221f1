"""Materials (`jaxrot.materials`): species, (S, S) parameter tables, mixing, walls of their own material.

(Against LAMMPS with two atom types and its mixing: benchmarks/peer/compare_laws.py, "Two species".)
"""

import dataclasses
import math

import jax
import numpy as np
import pytest

import jaxrot
from jaxrot import laws, materials

R, M = 0.5, 1.0
SOFT = "hertz/material 1e6 0 0.3 tangential mindlin NULL 0 0.5"
STIFF = "hertz/material 4e6 0 0.2 tangential mindlin NULL 0 0.5"


def _impact(scene, params, steps):
    """Largest overlap of two spheres meeting head-on at relative speed 1 (x along the line of centres)."""
    state = scene.init(np.array([[0.0, 0, 0], [2 * R, 0, 0]]), np.array([[0.5, 0, 0], [-0.5, 0, 0]]), params=params)
    _, frames = jaxrot.rollout(scene, state, params, steps, record_every=1)
    return float(np.max(2 * R - (np.asarray(frames.x)[:, 1, 0] - np.asarray(frames.x)[:, 0, 0])))


def test_unlike_spheres_meet_with_hertz_s_mixed_modulus():
    """A soft sphere against a stiff one: Hertz's overlap with E* = 1 / ((1 - nu1^2)/E1 + (1 - nu2^2)/E2),
    from the per-species parameters mixed by the law's rule (LAMMPS' for pair granular)."""
    law, soft = laws.from_lammps(SOFT)
    stiff = laws.from_lammps(STIFF)[1]
    table = materials.table(law, [soft, stiff])
    assert table.E.shape == (2, 2) and table.E[0, 0] == 1e6 and table.nu[0, 1] == pytest.approx(math.sqrt(0.06))
    e_star = 1 / ((1 - 0.3**2) / 1e6 + (1 - 0.2**2) / 4e6)
    overlap = (15 * (M / 2) / (16 * e_star * math.sqrt(R / 2))) ** 0.4
    t_c = 2 * math.sqrt(math.pi) * math.gamma(1.4) / math.gamma(0.9) * overlap
    scene = jaxrot.Scene([R, R], [M, M], dt=t_c / 200, law=law, damping_velocity="half_step", orientation=None,
                         species=[0, 1])
    # measured 1.2e-5 at t_c/200 (the same as one material's, test_granular)
    assert _impact(scene, table, 300) / overlap == pytest.approx(1, abs=5e-5)


def test_one_table_for_all_equals_one_material_to_the_last_bit():
    """Species whose tables hold one value everywhere run exactly as the scene without species (the gather
    is the only difference), and a scene without species carries no species arrays."""
    law, p = laws.from_lammps("hertz/material 1e6 50 0.3 tangential mindlin NULL 1.0 0.4 rolling sds 500 5 0.2")
    rng = np.random.default_rng(0)
    x = np.stack(np.meshgrid(*[np.arange(3) * 1.02] * 3, indexing="ij"), -1).reshape(-1, 3)
    v, w = rng.normal(size=x.shape), rng.normal(size=x.shape)
    kw = dict(dt=1e-4, law=law, orientation=None, walls=[jaxrot.Plane((0, 0, -0.5), (0, 0, 1))], gravity=(0, 0, -10))
    plain = jaxrot.Scene(np.full(27, R), np.ones(27), **kw)
    mixed = jaxrot.Scene(np.full(27, R), np.ones(27), species=np.arange(27) % 3, **kw)
    same = materials.table(law, [p] * 3)
    a = jaxrot.run(plain, plain.init(x + [0, 0, 0.01], v, w, params=p), p, n_steps=300)
    b = jaxrot.run(mixed, mixed.init(x + [0, 0, 0.01], v, w, params=same), same, n_steps=300)
    assert float(jaxrot.contacts_per_sphere(plain, a)) > 1
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))
    np.testing.assert_array_equal(np.asarray(a.omega), np.asarray(b.omega))
    assert plain.species is None and materials.per_contact(p, jaxrot.observables._pairs(plain, a)[0]) is p


def test_a_wall_of_its_own_material_and_gradients_by_table_entry():
    """A sphere of species 0 bounces on a floor of species 1: the contact uses entry [0, 1] (the lecture's
    spring-dashpot, whose restitution is a closed form), and d(rebound)/d(entry) is the entry's alone."""
    e_same, e_wall, t_c = 0.9, 0.5, 0.01
    params = materials.table(jaxrot.SpringDashpotHaffWerner(), [
        jaxrot.params_from_restitution(e_same, t_c, M),
        jaxrot.params_from_restitution(0.7, t_c, M),
    ], pairs={(0, 1): jaxrot.params_from_restitution(e_wall, t_c, M)})
    scene = jaxrot.Scene([R], [M], walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1), species=1)], dt=t_c / 200,
                         species=[0], orientation=None, damping_velocity="half_step")
    state = scene.init(np.array([[0.0, 0.0, R + 0.002]]), np.array([[0.0, 0.0, -1.0]]), params=params)

    def rebound(p):
        return jaxrot.rollout(scene, state, p, 400).v[0, 2]

    # measured: 1.7e-3 above the closed form at t_c/200 (the half-step damping is first order); the
    # other entries' restitutions (0.9, 0.7) are far outside the bound
    assert float(rebound(params)) == pytest.approx(e_wall, abs=3e-3)
    g = jax.grad(rebound)(params)
    assert float(g.gamma_n[0, 1] + g.gamma_n[1, 0]) < 0 and float(g.gamma_n[0, 0]) == 0 == float(g.gamma_n[1, 1])
    h = 1e-4 * float(params.gamma_n[0, 1])
    bump = np.zeros((2, 2))
    bump[0, 1] = bump[1, 0] = h
    fd = (rebound(dataclasses.replace(params, gamma_n=params.gamma_n + bump))
          - rebound(dataclasses.replace(params, gamma_n=params.gamma_n - bump))) / (2 * h)
    assert float(g.gamma_n[0, 1] + g.gamma_n[1, 0]) == pytest.approx(float(fd), rel=1e-6)


def test_from_lammps_with_species_and_refusals():
    law, p = laws.from_lammps({(0, 0): SOFT, (1, 1): STIFF, (0, 1): SOFT.replace("0.5", "0.9")})
    assert p.mu[0, 1] == p.mu[1, 0] == 0.9 and p.mu[1, 1] == 0.5
    with pytest.raises(ValueError, match=r"species \[1\] have no \(1, 1\) entry"):
        laws.from_lammps({(0, 0): SOFT, (0, 1): STIFF})
    with pytest.raises(ValueError, match="one scene has one law"):
        laws.from_lammps({(0, 0): SOFT, (1, 1): STIFF.replace("mindlin", "mindlin_rescale")})
    scene = jaxrot.Scene([R, R], [M, M], dt=1e-5, law=law, species=[0, 1])
    with pytest.raises(ValueError, match=r"GranularParams.E has shape \(3, 3\); give a scalar or an \(2, 2\) table"):
        scene.check_params(dataclasses.replace(p, E=np.full((3, 3), 1e6)))
    with pytest.raises(ValueError, match="GranularParams.E is not symmetric"):
        scene.check_params(dataclasses.replace(p, E=np.array([[1e6, 2e6], [3e6, 4e6]])))
    with pytest.raises(ValueError, match="a scene without species takes scalar parameters"):
        jaxrot.Scene([R, R], [M, M], dt=1e-5, law=law).check_params(p)
    with pytest.raises(ValueError, match="species must be 2 whole numbers >= 0"):
        jaxrot.Scene([R, R], [M, M], dt=1e-5, law=law, species=[0.5, 1])
    with pytest.raises(ValueError, match="a wall has species > 0 but the spheres have none"):
        jaxrot.Scene([R], [M], dt=1e-5, walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1), species=1)])
    # the dt check looks at every pair of species that can touch: two stiff spheres make the shortest contact
    jaxrot.Scene([R, R, R], [M, M, M], dt=1e-3, law=law, species=[0, 0, 1]).check_params(p)
    with pytest.raises(ValueError, match="exceeds 0.1 of the shortest contact duration"):
        jaxrot.Scene([R, R, R], [M, M, M], dt=1e-3, law=law, species=[0, 1, 1]).check_params(p)


def test_an_ensemble_over_table_entries_equals_its_members():
    """(B, S, S) tables batch an ensemble over materials; an (S, S) table is shared by all members."""
    from jaxrot import ensemble

    law, p = laws.from_lammps({(0, 0): SOFT.replace("mindlin NULL 0 0.5", "mindlin NULL 1.0 0.5"),
                               (1, 1): STIFF.replace("mindlin NULL 0 0.5", "mindlin NULL 1.0 0.5")})
    scene = jaxrot.Scene([R, R], [M, M], dt=2e-5, law=law, species=[0, 1], orientation=None)
    state = scene.init(np.array([[0.0, 0, 0], [0.96, 0.3, 0]]), np.array([[0.5, 0, 0], [-0.5, 0, 0]]), params=p)
    mus = [0.1, 0.6]
    members = [dataclasses.replace(p, mu=np.array([[0.5, m], [m, 0.3]])) for m in mus]
    batched = jax.tree_util.tree_map(lambda *a: np.stack(a), *members)
    out = ensemble.run(scene, state, batched, 2000)
    for i, member in enumerate(members):
        alone = jaxrot.run(scene, state, member, n_steps=2000)
        np.testing.assert_allclose(np.asarray(out.omega[i]), np.asarray(alone.omega), rtol=0, atol=1e-12)
    assert abs(float(out.omega[0, 0, 2] - out.omega[1, 0, 2])) > 1e-3  # the friction entry matters
    shared = ensemble.run(scene, ensemble.stack_states(scene, [state, state]), members[1], 2000)
    np.testing.assert_allclose(np.asarray(shared.omega[0]), np.asarray(out.omega[1]), rtol=0, atol=1e-12)


def test_a_checkpoint_knows_the_species():
    from jaxrot import io

    law, p = laws.from_lammps({(0, 0): SOFT, (1, 1): STIFF})
    a = jaxrot.Scene([R, R], [M, M], dt=1e-5, law=law, species=[0, 1])
    b = jaxrot.Scene([R, R], [M, M], dt=1e-5, law=law, species=[1, 0])
    plain = jaxrot.Scene([R, R], [M, M], dt=1e-5, law=law)
    fingerprints = {io.scene_fingerprint(s, np.float64) for s in (a, b, plain)}
    assert len(fingerprints) == 3
