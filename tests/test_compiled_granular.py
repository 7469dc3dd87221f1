"""The compiled pair granular kernel (`jaxrot.compiled_granular`) against the pure-JAX reference it replaces.

What it must give: the reference's forces, torques, overlap flags and new pair
history slot by slot (`jaxrot.forces.reference_pair_sums`), for every
sub-model it takes, at setup (dt = 0) and within a step; the same runs, with
contacts forming and breaking and the list rebuilding; and the reference's
derivatives; and the same of the walls' candidates (`jaxrot.forces.reference_block_sums`). The peer check
(LAMMPS) of the law itself is
benchmarks/peer/compare_laws.py, which runs on the default path.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import compiled, compiled_granular
from jaxrot.forces import reference_block_sums, reference_pair_sums
from jaxrot.walls import Cylinder, Plane, Rigid, SphereWall
from jaxrot.laws import from_lammps
from jaxrot.vector import Vec3

from test_compiled import needs_compiler

# each sub-model the kernel takes, at least once
TEXTS = {
    "hooke_linear_history_sds": "hooke 2e4 20 tangential linear_history 1e4 0.5 0.5 rolling sds 2e3 0 0.1",
    "hertz_material_mindlin_tsuji_marshall": (
        "hertz/material 1e5 0.3 0.3 tangential mindlin NULL 1.0 0.5 damping tsuji rolling sds 500 20 0.1 "
        "twisting marshall"),
    "hertz_viscoelastic_rescale_epsd2_twist_sds": (
        "hertz 1e5 20 damping viscoelastic tangential mindlin_rescale 1e4 0.5 0.4 rolling epsd2 0.2 "
        "twisting sds 10 1 0.1"),
    "dmt_nohistory_constant": "dmt 1e5 0.3 0.3 5 tangential linear_nohistory 0.5 0.4 rolling constant 0.1",
    "hooke_velocity_limit_damping": (
        "hooke 2e4 20 damping velocity tangential linear_history 1e4 0.5 0.5 limit_damping"),
    "hooke_mass_velocity_mindlin_contact_point": (
        "hooke 5e3 43 damping mass_velocity tangential mindlin 2.5e3 0.5 0.5 rolling sds 500 0 0.1"),
    "gran_hooke_history": "gran/hooke/history 2e4 NULL 40 NULL 0.5 1",
    "gran_hertz_history_limit_damping_contact_point": "gran/hertz/history 2e5 NULL 40 NULL 0.5 1 limit_damping",
}
DT = 2e-4


def _packed(n_side=4, spacing=0.97, seed=0):
    """A jittered cubic packing of spheres of diameter 1 in a periodic box (about 6 contacts each)."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = (grid + 0.5) * spacing + rng.uniform(-0.02, 0.02, grid.shape)
    return x, rng.normal(0, 1.0, x.shape), rng.normal(0, 2.0, x.shape), np.full(3, n_side * spacing)


def _scene(name, kernel, dtype="float64", walls=()):
    """The jittered packing under law TEXTS[name]: in its periodic box, or with `walls` in free space."""
    law, params = from_lammps(TEXTS[name])
    x, v, omega, side = _packed()
    arm = "contact_point" if name.endswith("contact_point") else "radius"
    radius = np.random.default_rng(1).uniform(0.47, 0.5, len(x))  # unequal radii and masses
    space = dict(walls=walls) if walls else dict(box=side)
    scene = jaxrot.Scene(radius, 8 * radius**3, dt=DT, skin=0.2, law=law, pair_kernel=kernel, contact_arm=arm,
                         **space)
    params = params.astype(dtype)
    state = scene.init(jnp.asarray(x, dtype), jnp.asarray(v, dtype), jnp.asarray(omega, dtype), params=params)
    return scene, state, params


def _random_history(law, idx, dtype, seed=2):
    """The law's pair history with random values in every listed slot (the kernel must read, not assume,
    them) and zero in the empty ones, as every list's history holds them (the remap starts a slot a
    rebuild fills from zero; the kernel does not visit empty slots); a_prev near the contacts' a, so that
    both of mindlin_rescale's branches are taken."""
    rng = np.random.default_rng(seed)
    listed = np.asarray(idx) < idx.shape[0]
    history = law.init_history(idx.shape, dtype)
    if isinstance(history, Vec3):  # GranHistory's: the shear displacement alone
        return _random_history(type("Shear", (), {"init_history": lambda self, *a: {"shear": history}})(), idx,
                               dtype, seed)["shear"]
    out = {}
    for key, value in history.items():
        scale = {"shear": 3e-3, "roll": 3e-3, "twist": 1e-2, "a_prev": 0.05}[key]
        draw = lambda: jnp.asarray(np.where(listed, rng.uniform(0, 2, idx.shape) * scale, 0), dtype)  # noqa: E731
        out[key] = Vec3(draw(), draw(), draw()) if isinstance(value, Vec3) else draw()
    return out


def _close(got, want, rtol, what):
    for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got)):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        assert a.shape == b.shape, what
        np.testing.assert_allclose(b, a, rtol=0, atol=rtol * (np.max(np.abs(a)) or 1.0), err_msg=what)


@needs_compiler
@pytest.mark.parametrize("update", [True, False], ids=["step", "setup"])
@pytest.mark.parametrize("name,dtype", [(n, "float64") for n in TEXTS]
                         + [("hertz_material_mindlin_tsuji_marshall", "float32"),
                            ("hertz_viscoelastic_rescale_epsd2_twist_sds", "float32"), ("gran_hooke_history", "float32")])
def test_the_kernel_gives_the_reference_sums_and_history_slot_by_slot(name, dtype, update):
    """float64: within 1e-12 of each output's largest entry (measured: 4e-16 to 2e-15). float32: as close
    to the float64 reference as the float32 reference is, within 3x (or 2e-6 of the largest entry): the
    overlap R_i + R_j - r cancels, so both carry float32's error of r amplified (measured up to 4e-5
    of a slot's history, the same size for both)."""
    scene, state, params = _scene(name, "cpu", dtype)
    assert scene.pair_kernel == "cpu"
    nb = state.neighbors
    d = jnp.asarray(np.random.default_rng(5).normal(0, 0.01, state.x.shape), dtype)  # moved since the rebuild
    history = _random_history(scene.law, nb.idx, dtype)
    dt = DT if update else 0.0
    args = (d, state.v, state.omega, nb.idx, nb.offset, params, history)
    reference = jax.jit(lambda *a: reference_pair_sums(scene, *a, dt=dt))
    want = reference(*args)
    got = jax.jit(lambda *a: compiled.law_pair_sums(scene, *a, dt))(*args)
    assert float(jnp.mean(jaxrot.contacts_per_sphere(scene, state))) > 3
    outputs = ((0, "force"), (1, "torque"), (3, "history"))
    if dtype == "float64":
        for k, what in outputs:
            _close(got[k], want[k], 1e-12, f"{name}: {what}")
    else:
        wide = lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a  # noqa: E731
        exact = jax.jit(lambda *a: reference_pair_sums(scene, *a, dt=dt))(*jax.tree_util.tree_map(wide, args))
        for k, what in outputs:
            for e, w, g in zip(*(jax.tree_util.tree_leaves(o[k]) for o in (exact, want, got))):
                e, w, g = (np.asarray(a, np.float64) for a in (e, w, g))
                floor = 2e-6 * (np.max(np.abs(e)) or 1.0)
                assert np.max(np.abs(g - e)) <= 3 * np.max(np.abs(w - e)) + floor, f"{name}: {what}"
    assert int(got[2]) == int(want[2])
    assert jax.tree_util.tree_structure(got[3]) == jax.tree_util.tree_structure(want[3])
    # a slot out of contact (or empty) keeps no history
    mask = np.asarray(jaxrot.contacts.pair_contacts(d, state.v, state.omega, jnp.asarray(scene.radius, dtype),
                                                    nb.idx, nb.offset).mask)
    assert 0 < mask.sum() < mask.size
    for leaf in jax.tree_util.tree_leaves(got[3]):
        assert np.all(np.asarray(leaf)[~mask] == 0)


def _mask(scene, state):
    """Which (i, j) pairs touch in `state`, an (N, N) bool array."""
    x = np.asarray(state.x)
    d = x[:, None] - x[None]
    d -= scene.box * np.round(d / scene.box)
    gap = np.linalg.norm(d, axis=-1) - (scene.radius[:, None] + scene.radius[None])
    return (gap < 0) & ~np.eye(len(x), dtype=bool)


def _canonical(state):
    """The pair history with each row's slots ordered by partner (the compiled rebuild lists a row's
    partners in another order than the pure-JAX one)."""
    idx = np.asarray(state.neighbors.idx)
    order = np.argsort(idx, axis=1, kind="stable")
    return (np.take_along_axis(idx, order, 1),
            [np.take_along_axis(np.asarray(h), order, 1) for h in jax.tree_util.tree_leaves(state.history[0])])


@needs_compiler
def test_a_run_with_contacts_forming_breaking_and_rebuilds_is_the_reference_run():
    """1000 steps of a hot packing (contacts form and break, the list rebuilds): positions within 1e-12
    (measured 2.7e-14), spins within 1e-10 (measured 1.4e-12), histories within 1e-11 (measured 4.5e-13,
    of springs up to 0.24)."""
    name = "hertz_viscoelastic_rescale_epsd2_twist_sds"
    runs = {}
    for kernel in ("jax", "cpu"):
        scene, state, params = _scene(name, kernel)
        step = jaxrot.make_step(scene)
        run = jax.jit(lambda s: jax.lax.scan(lambda s, _: (step(s, params), s.neighbors.reference_position[0, 0]),
                                             s, None, 1000))
        end, built_at = run(state)
        runs[kernel] = end
        assert int(end.error) == 0
        assert len(np.unique(np.asarray(built_at))) >= 3  # the list was rebuilt (measured: 5 lists)
        touching = [set(zip(*np.nonzero(np.asarray(_mask(scene, s))))) for s in (state, end)]
        assert touching[0] - touching[1] and touching[1] - touching[0]  # contacts broke and formed
        # what the kernel takes for granted and does not visit: the empty slots hold no history
        empty = np.asarray(end.neighbors.idx) >= scene.n
        assert empty.any()
        for h in jax.tree_util.tree_leaves(end.history[0]):
            assert np.all(np.asarray(h)[empty] == 0)
    a, b = runs["jax"], runs["cpu"]
    np.testing.assert_allclose(np.asarray(b.x), np.asarray(a.x), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(b.omega), np.asarray(a.omega), rtol=0, atol=1e-10)
    (ia, ha), (ib, hb) = _canonical(a), _canonical(b)
    assert np.array_equal(ia, ib)
    for p, q in zip(ha, hb):
        np.testing.assert_allclose(q, p, rtol=0, atol=1e-11)
    assert max(np.max(np.abs(h)) for h in ha) > 1e-3  # springs were loaded


@needs_compiler
def test_a_vmap_over_mu_gives_each_member_the_loop_s_run():
    """Per-member runs of a vmap over mu on the kernel's path (one kernel call takes every member) equal the
    loop's, bit for bit; and the loop's runs are the pure-JAX path's (the run test above). The kernel's
    derivatives: through a run, AD on the kernel's path equals converged finite differences for Hertz-Mindlin
    with its history (tests/test_sensitivity.py, the default path is the kernel's); the walls' custom_jvp
    wiring below equals the reference's."""
    scene, state, params = _scene("hertz_material_mindlin_tsuji_marshall", "cpu")
    step = jaxrot.make_step(scene)
    mus = jnp.array([0.2, 0.5, 0.8])
    batch = jax.vmap(lambda mu: dataclasses.replace(params, mu=mu))(mus)
    run = jax.jit(jax.vmap(lambda p: jax.lax.fori_loop(0, 60, lambda i, s: step(s, p), state).x))
    members = run(batch)
    one = jax.jit(lambda p: jax.lax.fori_loop(0, 60, lambda i, s: step(s, p), state).x)
    for k, mu in enumerate(mus):
        np.testing.assert_array_equal(np.asarray(members[k]), np.asarray(one(dataclasses.replace(params, mu=mu))))
    assert not np.array_equal(np.asarray(members[0]), np.asarray(members[2]))  # mu moved them


# a floor, a turning drum and a ball moving through the spheres (a wall's velocity and spin in the contacts)
# (the packing's bottom layer, corner columns and middle eight pressed about 0.1 into them)
WALLS = (Plane((0, 0, 0.05), (0, 0, 1)),
         Cylinder((1.94, 1.94, 0), (0, 0, 1), 2.45, motion=Rigid(angular_velocity=(0, 0, 3))),
         SphereWall((1.94, 1.94, 1.94), 0.45, inside=False, motion=Rigid(velocity=(0.5, -0.2, 0.1))))


def _walled(name, kernel, dtype):
    """The packing in a floor, a turning drum and around a moving ball, many spheres pressed into them."""
    return _scene(name, kernel, dtype, walls=WALLS)


# the block shares the law (touch) with the pairs, whose test above takes every option set: here the parts of
# its own (the wall's lever arm, gran/*/history's arm, the contact-point arm, mindlin_rescale's and the rolling
# and twisting histories in a block's layout, float32)
BLOCK_CASES = [("hertz_material_mindlin_tsuji_marshall", "float64"),
               ("hertz_viscoelastic_rescale_epsd2_twist_sds", "float64"),
               ("hooke_mass_velocity_mindlin_contact_point", "float64"),
               ("gran_hertz_history_limit_damping_contact_point", "float64"),
               ("hertz_material_mindlin_tsuji_marshall", "float32")]


@needs_compiler
@pytest.mark.parametrize("name,dtype", BLOCK_CASES)
def test_the_kernel_gives_the_reference_sums_and_history_of_the_walls_candidates(name, dtype):
    """The walls' block (N, W; 38 of its 192 candidates touch), with random histories, within a step and at
    setup: float64 within 1e-12 of each output's largest entry (measured, all 8 option sets: up to 1.1e-15);
    float32 within 3e-6 (the geometry is the block's, so no overlap cancels; measured: up to 6.3e-7, a few
    roundoffs of float32 in another order)."""
    scene, state, params = _walled(name, "cpu", dtype)
    block = jaxrot.contacts.scene_wall_contacts(scene, state.x, state.v, state.omega, None, 0.3, state.walls)
    assert 10 < int(jnp.sum(block.mask)) < block.mask.size  # many spheres touch a wall, not all
    history = _random_history(scene.law, block.mask, dtype)
    for dt in (DT, 0.0):
        want = jax.jit(lambda b, p, h: reference_block_sums(scene, b, p, h, dt))(block, params, history)
        got = jax.jit(lambda b, p, h: compiled.law_block_sums(scene, b, p, h, dt))(block, params, history)
        for k, what in ((0, "force"), (1, "torque"), (3, "history")):
            _close(got[k], want[k], 1e-12 if dtype == "float64" else 3e-6, f"{name}, dt {dt}: {what}")
        assert int(got[2]) == int(want[2])
        for leaf in jax.tree_util.tree_leaves(got[3]):  # a candidate out of contact keeps no history
            assert np.all(np.asarray(leaf)[~np.asarray(block.mask)] == 0)


@needs_compiler
def test_the_walls_derivatives_and_vmap_are_the_reference_ones():
    """The block's custom_jvp wiring: d/d(params, positions, history) of a weighted sum of the walls' forces,
    torques and new history through `law_block_sums` equals the reference's (1e-12 of the largest entry; a
    differentiated call evaluates the reference, so this checks the wiring, not the kernel). And a vmap over
    mu_roll with the block unbatched (the Contacts' broadcast fields under broadcast_all) gives each member the
    reference's sums (1e-12)."""
    scene, state, params = _walled("hertz_material_mindlin_tsuji_marshall", "cpu", "float64")
    history = _random_history(scene.law, np.zeros((scene.n, len(WALLS))), "float64")
    w = jnp.asarray(np.random.default_rng(3).normal(size=(scene.n, 3)))

    def loss(sums):
        def value(p, x, h):
            block = jaxrot.contacts.scene_wall_contacts(scene, x, state.v, state.omega, None, 0.3, state.walls)
            force, torque, _, new = sums(scene, block, p, h, DT)
            return jnp.sum(w * force) + jnp.sum(w * torque) + sum(jnp.sum(a) for a in jax.tree_util.tree_leaves(new))
        return value

    want = jax.jit(jax.grad(loss(reference_block_sums), argnums=(0, 1, 2)))(params, state.x, history)
    got = jax.jit(jax.grad(loss(compiled.law_block_sums), argnums=(0, 1, 2)))(params, state.x, history)
    _close(got, want, 1e-12, "d / d(params, x, history)")
    assert float(jnp.abs(got[0].mu)) > 0 and float(jnp.max(jnp.abs(got[1]))) > 0

    block = jaxrot.contacts.scene_wall_contacts(scene, state.x, state.v, state.omega, None, 0.3, state.walls)
    batch = jax.vmap(lambda m: dataclasses.replace(params, mu_roll=m))(jnp.array([0.05, 0.1, 0.3]))
    members = jax.jit(jax.vmap(lambda p: compiled.law_block_sums(scene, block, p, history, DT)))(batch)
    for k, m in enumerate([0.05, 0.1, 0.3]):
        one = reference_block_sums(scene, block, dataclasses.replace(params, mu_roll=jnp.float64(m)), history, DT)
        for i in (0, 1, 3):
            _close(jax.tree_util.tree_map(lambda a: a[k], members[i]), one[i], 1e-12, f"member {k}")
    assert not np.allclose(np.asarray(members[1][0]), np.asarray(members[1][2]))  # mu_roll changed the torques


def test_unsupported_options_say_why_and_auto_takes_pure_jax():
    law, _ = from_lammps("jkr 1e5 0.3 0.3 5 tangential mindlin NULL 1.0 0.5")
    assert "jkr" in compiled_granular.unsupported(law)
    smooth = jaxrot.laws.Granular(normal="hooke", tangential="linear_history", smoothing=0.1)
    assert "smoothing" in compiled_granular.unsupported(smooth)
    scene = jaxrot.Scene([0.5, 0.5], [1.0, 1.0], dt=1e-4, law=smooth)
    assert scene.pair_kernel == "jax"
    with pytest.raises(ValueError, match="smoothing > 0; use pair_kernel='jax'"):
        jaxrot.Scene([0.5, 0.5], [1.0, 1.0], dt=1e-4, law=smooth, pair_kernel="cpu")


@needs_compiler
def test_species_tables_give_the_reference_sums_pairs_and_walls():
    """Three species of spheres and walls of two more, every parameter an (S, S) table (`jaxrot.materials`,
    mixed by the law's rule, one pair given): the kernel's sums and histories of the pairs and of the walls'
    candidates, with random histories, equal the reference's slot by slot (1e-12 of the largest entry;
    measured: up to 5.9e-14, the pairs' history, 8e-15 their torque). And a 300-step run in the moving walls
    (the drum turning, the ball moving) equals the pure-JAX run: positions within 1e-12 (measured 2.2e-15),
    the walls' histories within 1e-8 of the largest spring (measured 2.4e-15 absolute, springs over
    1e-2). Under vmap, two members with other tables (mu and kt scaled) each get the reference's sums
    (1e-12), pairs and walls; d / d(tables, displacements, history) of the pairs' sums through the kernel's
    custom_jvp equals the reference's (1e-12). One law with every table entry the kernel reads at setup (kt
    and tsuji's damping from E, nu, e; rolling; marshall's twisting from kt and mu); gran/*/history takes its
    entry in the same place (`touch`), measured as close in a scratch run (4.4e-14), not asserted here."""
    name = "hertz_material_mindlin_tsuji_marshall"
    law, base = from_lammps(TEXTS[name])
    fields = [f.name for f in dataclasses.fields(base)]
    rng = np.random.default_rng(7)
    per_species = [dataclasses.replace(base, **{f: getattr(base, f) * rng.uniform(0.5, 1.5) for f in fields
                                                if f not in ("nu", "xt") and float(getattr(base, f)) != 0})
                   for _ in range(5)]
    params = jaxrot.materials.table(law, per_species, pairs={(0, 1): per_species[4]})
    walls = tuple(dataclasses.replace(w, species=s) for w, s in zip(WALLS, (3, 4, 3)))
    x, v, omega, _ = _packed()
    radius = np.random.default_rng(1).uniform(0.47, 0.5, len(x))
    species = np.arange(len(x)) % 3
    ends = {}
    for kernel in ("cpu", "jax"):  # both runs from the kernel's start (its setup forces, the reference's to 1e-15)
        scene = jaxrot.Scene(radius, 8 * radius**3, dt=DT, skin=0.2, law=law, pair_kernel=kernel, walls=walls,
                             species=species)
        assert scene.pair_kernel == kernel
        if kernel == "cpu":
            state = scene.init(jnp.asarray(x), jnp.asarray(v), jnp.asarray(omega), params=params)
        step = jaxrot.make_step(scene)
        ends[kernel] = jax.jit(lambda s, step=step: jax.lax.fori_loop(0, 300, lambda i, s: step(s, params), s))(state)
        assert int(ends[kernel].error) == 0
    nb = state.neighbors
    d = jnp.asarray(np.random.default_rng(5).normal(0, 0.01, state.x.shape))
    history = _random_history(law, nb.idx, "float64")
    args = (d, state.v, state.omega, nb.idx, nb.offset, params, history)
    reference = jax.jit(lambda *a: reference_pair_sums(scene, *a, dt=DT))
    want = reference(*args)
    got = jax.jit(lambda *a: compiled.law_pair_sums(scene, *a, DT))(*args)
    for k, what in ((0, "force"), (1, "torque"), (3, "history")):
        _close(got[k], want[k], 1e-12, f"{name}, pairs: {what}")
    assert int(got[2]) == int(want[2])
    one = reference(*args[:5], jaxrot.materials.table(law, per_species[:1] * 5), history)  # one material's differ
    assert not np.allclose(np.asarray(one[0]), np.asarray(want[0]))
    # members of a vmap, each its own tables (the kernel's per-member offsets), and the custom_jvp's wiring
    scaled = jax.vmap(lambda f: dataclasses.replace(params, mu=params.mu * f, kt=params.kt * f))(jnp.array([1.0, 1.6]))
    members = jax.jit(jax.vmap(lambda p: compiled.law_pair_sums(scene, *args[:5], p, history, DT)))(scaled)
    for m in range(2):
        member = reference(*args[:5], jax.tree_util.tree_map(lambda a: a[m], scaled), history)
        for k in (0, 1, 3):
            _close(jax.tree_util.tree_map(lambda a: a[m], members[k]), member[k], 1e-12, f"pairs, member {m}")
    w = jnp.asarray(np.random.default_rng(3).normal(size=d.shape))

    def loss(sums):
        def value(p, d, h):
            force, torque, _, new = sums(scene, d, *args[1:5], p, h, DT)
            return jnp.sum(w * force) + jnp.sum(w * torque) + sum(jnp.sum(a) for a in jax.tree_util.tree_leaves(new))
        return value

    grads = [jax.jit(jax.grad(loss(f), argnums=(0, 1, 2)))(params, d, history)
             for f in (lambda *a: reference_pair_sums(*a[:-1], dt=a[-1]), compiled.law_pair_sums)]
    _close(grads[1], grads[0], 1e-12, "pairs: d / d(tables, d, history)")
    assert float(jnp.max(jnp.abs(grads[1][0].mu))) > 0
    block = jaxrot.contacts.scene_wall_contacts(scene, state.x, state.v, state.omega, None, 0.3, state.walls)
    assert 10 < int(jnp.sum(block.mask)) < block.mask.size
    history = _random_history(law, block.mask, "float64")
    want = jax.jit(lambda b, h: reference_block_sums(scene, b, params, h, DT))(block, history)
    got = jax.jit(lambda b, h: compiled.law_block_sums(scene, b, params, h, DT))(block, history)
    for k, what in ((0, "force"), (1, "torque"), (3, "history")):
        _close(got[k], want[k], 1e-12, f"{name}, walls: {what}")
    assert int(got[2]) == int(want[2])
    members = jax.jit(jax.vmap(lambda p: compiled.law_block_sums(scene, block, p, history, DT)))(scaled)
    for m in range(2):
        member = reference_block_sums(scene, block, jax.tree_util.tree_map(lambda a: a[m], scaled), history, DT)
        for k in (0, 1, 3):
            _close(jax.tree_util.tree_map(lambda a: a[m], members[k]), member[k], 1e-12, f"walls, member {m}")
    a, b = ends["jax"], ends["cpu"]
    np.testing.assert_allclose(np.asarray(b.x), np.asarray(a.x), rtol=0, atol=1e-12)
    _close(b.history[1], a.history[1], 1e-8, "the walls' history")
    assert max(float(jnp.max(jnp.abs(h))) for h in jax.tree_util.tree_leaves(a.history[1])) > 1e-2  # springs loaded
