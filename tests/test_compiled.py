"""The compiled pair kernel (Scene(pair_kernel="cpu")) against the pure-JAX reference it replaces."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import compiled, ensemble, errors
from jaxrot.forces import lecture_pair_sums
from jaxrot.laws import SpringDashpotHaffWerner

PARAMS = jaxrot.ContactParams(k_n=1e4, gamma_n=5.0, gamma_t=3.0, mu=0.4)


def _compiler_or_none():
    try:
        return compiled._compiler()
    except compiled.KernelBuildError:
        return None


# The kernel is built on first use with the machine's C++ compiler; where there is none the
# error-path tests below still run.
needs_compiler = pytest.mark.skipif(_compiler_or_none() is None, reason="no C++ compiler ($CXX, g++, c++, clang++)")


def _packed(n_side=5, spacing=0.97, seed=0):
    """A jittered cubic packing of n_side^3 spheres of diameter 1 in a periodic box: ~6 contacts each."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = (grid + 0.5) * spacing + rng.uniform(-0.02, 0.02, grid.shape)
    n = len(x)
    return x, rng.normal(0, 1.0, (n, 3)), rng.normal(0, 2.0, (n, 3)), np.full(3, n_side * spacing)


def _both(dtype="float64", box=True, walls=(), **options):
    x, v, omega, side = _packed()
    n = len(x)
    kw = dict(box=side if box else None, walls=walls, dt=1e-3, skin=0.2, **options)
    scenes = {k: jaxrot.Scene(np.full(n, 0.5), np.ones(n), pair_kernel=k, **kw) for k in ("jax", "cpu")}
    states = {k: s.init(jnp.asarray(x, dtype), v, omega) for k, s in scenes.items()}
    return scenes, states


@needs_compiler
@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize(
    "options",
    [
        {},
        {"contact_arm": "contact_point"},
        {"clamp_normal": True},
        {"friction": False},
    ],
    ids=["lecture", "contact_point", "clamp", "no_friction"],
)
def test_kernel_gives_the_reference_pair_forces_and_torques(dtype, options):
    scenes, states = _both(dtype, **options)
    scene, s = scenes["cpu"], states["cpu"]
    p = PARAMS.astype(dtype)
    # the spheres moved a little since the list was built: the kernel adds the displacements to the offsets
    d = jnp.asarray(np.random.default_rng(5).normal(0, 0.01, s.x.shape), dtype)
    nb = s.neighbors
    ref = lecture_pair_sums(scene, d, s.v, s.omega, nb.idx, nb.offset, p)
    got = jax.jit(lambda s, p: compiled.pair_sums(lecture_pair_sums, scene, d, s.v, s.omega, nb.idx, nb.offset, p))(s, p)
    contacts = float(jnp.mean(jaxrot.contacts_per_sphere(scene, s)))
    assert contacts > 3  # a scene with many contacts, some sliding and some sticking
    rtol = 1e-12 if dtype == "float64" else 2e-5
    for a, b, name in zip(ref[:2], got[:2], ("force", "torque")):
        scale = float(jnp.max(jnp.abs(a))) or 1.0
        assert b.dtype == a.dtype
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=rtol * scale, err_msg=name)
    assert bool(got[2]) == bool(ref[2])
    if options.get("friction") is False:
        assert float(jnp.max(jnp.abs(got[1]))) == 0.0


def _kernel_sums(scene, d, v, omega, idx, offset, params):
    return compiled.pair_sums(lecture_pair_sums, scene, d, v, omega, idx, offset, params)


def _projected(sums, scene, nb, g_force, g_torque):
    """sum(force g_force + torque g_torque) of the pair sums over the list nb, a function of
    (x, v, omega, params), the positions entering through the displacements since nb was built."""

    def loss(x, v, omega, params):
        d = jaxrot.contacts.displacements(x, None, nb.reference_position, scene.box)
        force, torque, _ = sums(scene, d, v, omega, nb.idx, nb.offset, params)
        return jnp.sum(force * g_force) + jnp.sum(torque * g_torque)

    return loss


def _assert_trees_close(got, want, rtol, what=""):
    for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got)):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        assert np.all(np.isfinite(b)), what
        np.testing.assert_allclose(b, a, rtol=0, atol=rtol * (np.max(np.abs(a)) or 1.0), err_msg=what)


@needs_compiler
@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize(
    "options",
    [{}, {"contact_arm": "contact_point"}, {"clamp_normal": True}, {"friction": False}],
    ids=["lecture", "contact_point", "clamp", "no_friction"],
)
def test_kernel_cotangents_equal_the_reference_vjp(dtype, options):
    """Reverse mode runs the compiled reverse loop; it must give jax.vjp of the pure-JAX reference.

    float64: to roundoff (1e-12 of the largest entry). float32: against the float64 reference
    to 2e-3, the size of float32's own error here (the mu cotangent sums a few sliding pairs'
    terms of both signs; the float32 reference is 8e-5 off, the kernel 4e-4).
    """
    scenes, states = _both(dtype, **options)
    scene, s = scenes["cpu"], states["cpu"]
    rng = np.random.default_rng(3)
    g_force, g_torque = (rng.normal(size=s.x.shape) for _ in range(2))

    def grads(sums, dtype):
        args = (s.x.astype(dtype), s.v.astype(dtype), s.omega.astype(dtype), PARAMS.astype(dtype))
        nb = jax.tree_util.tree_map(lambda a: a.astype(dtype) if a.dtype.kind == "f" else a, s.neighbors)
        loss = _projected(sums, scene, nb, jnp.asarray(g_force, dtype), jnp.asarray(g_torque, dtype))
        return jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*args)

    got = grads(_kernel_sums, dtype)
    assert all(a.dtype == jnp.dtype(dtype) for a in jax.tree_util.tree_leaves(got))
    _assert_trees_close(got, grads(lecture_pair_sums, "float64"), 1e-12 if dtype == "float64" else 2e-3)
    if options.get("friction") is False:
        assert float(got[3].gamma_t) == 0.0 and float(got[3].mu) == 0.0


@needs_compiler
@pytest.mark.parametrize(
    "case", ["zero_slip_no_spin", "coincident_centres", "clamp_on", "zero_cap_at_zero_slip"]
)
def test_kernel_cotangents_are_the_reference_ones_where_naive_code_gives_nan(case):
    """Two spheres in the cases the issue names: finite, and equal to the reference's conventions."""
    x = [[0.0, 0, 0], [0.95, 0, 0]]
    v = [[1.0, 0, 0], [-1.0, 0, 0]]  # head on: no tangential slip, no spin
    params, options = PARAMS, {}
    if case == "coincident_centres":
        x = [[0.0, 0, 0], [0.0, 0, 0]]
    if case == "clamp_on":  # separating so fast that k_n overlap - gamma_n v_n < 0
        x, v, options = [[0.0, 0, 0], [0.99, 0, 0]], [[-20.0, 0.3, 0], [20.0, 0, 0]], {"clamp_normal": True}
    if case == "zero_cap_at_zero_slip":
        params = dataclasses.replace(PARAMS, mu=0.0)
    scene = jaxrot.Scene([0.5, 0.5], [1.0, 1.0], dt=1e-3, pair_kernel="cpu", **options)
    s = scene.init(jnp.asarray(x), jnp.asarray(v))
    g = jnp.asarray([[0.3, -1.2, 0.7], [1.1, 0.4, -0.5]])
    args = (s.x, s.v, s.omega, params.astype(jnp.float64))
    want = jax.grad(_projected(lecture_pair_sums, scene, s.neighbors, g, 2 * g), (0, 1, 2, 3))(*args)
    got = jax.grad(_projected(_kernel_sums, scene, s.neighbors, g, 2 * g), (0, 1, 2, 3))(*args)
    _assert_trees_close(got, want, 1e-12, case)
    largest = max(float(jnp.max(jnp.abs(a))) for a in got[:3])
    if case == "clamp_on":  # no force, so no derivative: F_n = max(., 0) = 0 and the cap mu |F_n| = 0
        assert largest == 0.0
    else:
        assert largest > 0  # the contact is there and has a derivative


@needs_compiler
def test_reverse_mode_through_the_kernel_never_evaluates_the_reference():
    scenes, states = _both()
    scene, s = scenes["cpu"], states["cpu"]
    loss = _projected(_kernel_sums, scene, s.neighbors, s.v, s.omega)
    program = str(jax.make_jaxpr(jax.grad(loss, (0, 1, 2, 3)))(s.x, s.v, s.omega, PARAMS))
    assert "jaxrot_pair_cotangents" in program
    assert "jaxrot_pair_tangents" not in program and "gather" not in program  # the reference gathers partners


@needs_compiler
@pytest.mark.slow  # CI's budget: first derivatives through the kernel stay in CI
def test_second_derivatives_vmap_and_eager_gradients_through_the_kernel_are_the_reference_ones():
    scenes, states = _both()
    scene, s = scenes["cpu"], states["cpu"]

    def of_mu(sums):
        loss = _projected(sums, scene, s.neighbors, s.v, s.omega)
        return lambda mu, x: loss(x, s.v, s.omega, dataclasses.replace(PARAMS, mu=mu))

    kernel, reference = of_mu(_kernel_sums), of_mu(lecture_pair_sums)
    mu = jnp.asarray(0.4)
    for order in (lambda f: jax.grad(jax.grad(f)), lambda f: jax.jacfwd(jax.grad(f)),
                  lambda f: jax.grad(lambda m, x: jnp.sum(jax.grad(f, 1)(m, x) ** 2))):
        _assert_trees_close(order(kernel)(mu, s.x), order(reference)(mu, s.x), 1e-10, "second order")
    mus = jnp.asarray([0.05, 0.4, 0.9])
    xs = jnp.stack([s.x, s.x + 0.01, s.x - 0.01])
    batched = jax.vmap(jax.grad(kernel, (0, 1)))(mus, xs)
    for i in range(3):
        _assert_trees_close([a[i] for a in batched], jax.grad(reference, (0, 1))(mus[i], xs[i]), 1e-12, "vmap")
    _assert_trees_close(jax.grad(kernel, (0, 1))(mu, s.x), jax.jit(jax.grad(kernel, (0, 1)))(mu, s.x), 1e-14, "eager")


@needs_compiler
def test_rollout_with_the_kernel_follows_the_reference_with_walls_gravity_and_free_space():
    floor = jaxrot.Plane(point=(0, 0, 0), normal=(0, 0, 1))
    scenes, states = _both(box=False, walls=[floor], gravity=(0, 0, -9.81))
    finals = {k: jaxrot.rollout(scenes[k], states[k], PARAMS, 200) for k in scenes}
    assert int(finals["cpu"].error) == 0
    for field in ("x", "v", "omega", "force", "torque"):
        a, b = getattr(finals["jax"], field), getattr(finals["cpu"], field)
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-9 * float(jnp.max(jnp.abs(a))),
                                   err_msg=field)


@needs_compiler
def test_gradients_through_a_rollout_with_the_kernel_equal_the_reference_gradients():
    scenes, states = _both()

    def loss(kernel, params):
        final = jaxrot.rollout(scenes[kernel], states[kernel], params, 30, checkpoint="step")
        return jnp.sum(final.v**2) + jnp.sum(final.omega**2)

    grads = {k: jax.grad(lambda p, k=k: loss(k, p))(PARAMS) for k in scenes}
    forward = jax.jacfwd(lambda mu: loss("cpu", dataclasses.replace(PARAMS, mu=mu)))(0.4)
    for name in ("k_n", "gamma_n", "gamma_t", "mu"):
        a, b = float(getattr(grads["jax"], name)), float(getattr(grads["cpu"], name))
        assert np.isfinite(b) and b == pytest.approx(a, rel=1e-9), name
    assert float(forward) == pytest.approx(float(grads["cpu"].mu), rel=1e-9)


@needs_compiler
def test_vmapped_members_with_the_kernel_equal_their_single_runs():
    scenes, states = _both()
    scene = scenes["cpu"]
    mu = jnp.asarray([0.1, 0.4, 0.9])
    params = jaxrot.ContactParams(k_n=1e4, gamma_n=5.0, gamma_t=3.0, mu=mu)
    batched = ensemble.rollout(scene, states["cpu"], params, 40, group_size=3)
    for i in range(3):
        single = jaxrot.rollout(scene, states["cpu"], ensemble.member(params, i), 40)
        np.testing.assert_allclose(np.asarray(batched.x[i]), np.asarray(single.x), rtol=0, atol=1e-12)


@needs_compiler
def test_kernel_raises_the_overlap_flag_like_the_reference():
    x = np.array([[0.0, 0, 0], [0.5, 0, 0]])  # overlap 0.5 of radius 0.5: above max_overlap 0.3
    flags = {}
    for k in ("jax", "cpu"):
        scene = jaxrot.Scene([0.5, 0.5], [1.0, 1.0], dt=1e-3, pair_kernel=k)
        flags[k] = int(jaxrot.rollout(scene, scene.init(x), PARAMS, 1).error)
    assert flags["cpu"] == flags["jax"] and flags["cpu"] & errors.EXCESSIVE_OVERLAP


def test_bad_pair_kernel_choices_say_what_to_use():
    with pytest.raises(ValueError, match="pair_kernel = 'gpu'; choose one of"):
        jaxrot.Scene([0.5], [1.0], dt=1e-3, pair_kernel="gpu")

    class Other(SpringDashpotHaffWerner):
        pass

    with pytest.raises(ValueError, match="lecture's law .* only.*pair_kernel='jax'"):
        jaxrot.Scene([0.5], [1.0], dt=1e-3, pair_kernel="cpu", law=Other())


@needs_compiler
@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("box", [True, False])
def test_compiled_rebuild_lists_the_reference_pairs_and_offsets(dtype, box):
    rng = np.random.default_rng(3)
    n = 400
    x = jnp.asarray(rng.uniform(0.0, 8.0, (n, 3)), dtype)  # a gas (packing 0.4), some pairs in contact
    side = [8.0, 8.5, 9.0] if box else None
    active = jnp.asarray(rng.uniform(size=n) < 0.85)
    scenes = {k: jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=side, dt=1e-3, pair_kernel=k) for k in ("jax", "cpu")}
    template = scenes["jax"].init(x).neighbors
    assert template.cell_list_fn is not None  # the compiled rows serve lists on a cell grid
    for mask in (None, active):
        ref, new = (jaxrot.neighbors.rebuild_now(scenes[k], template, x, mask) for k in ("jax", "cpu"))
        ref_idx, new_idx = np.asarray(ref.idx), np.asarray(new.idx)
        for i in range(n):
            assert sorted(ref_idx[i][ref_idx[i] < n]) == sorted(new_idx[i][new_idx[i] < n])
            listed = new_idx[i] < n
            assert listed[: listed.sum()].all()  # each row's neighbours first
            order = {j: k for k, j in enumerate(ref_idx[i]) if j < n}
            for k in np.flatnonzero(listed):  # the same offsets to the last bit
                np.testing.assert_array_equal(np.asarray(new.offset)[:, i, k],
                                              np.asarray(ref.offset)[:, i, order[new_idx[i, k]]])
            assert (np.asarray(new.offset)[:, i, ~listed] == 0).all()
        assert not new.did_buffer_overflow
    assert (ref_idx < n).sum() > 3 * n  # a real test: 3.9 neighbours a listed sphere (measured)
    small = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=side, dt=1e-3, capacity=3, pair_kernel="cpu")
    assert jaxrot.neighbors.rebuild_now(small, small.init(x).neighbors, x).did_buffer_overflow


@needs_compiler
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_the_compiled_update_rebuilds_exactly_when_the_test_says_and_counts_its_rebuilds(dtype):
    """The kernel's in-step update (its own half-skin test, `neighbors.update` on the CPU) against
    `neighbors.needs_rebuild` and an unconditional rebuild: a sphere moved just under skin/2 (across the
    periodic edge) keeps the list; just over, rebuilds it (reference positions x, the rebuild's rows,
    `rebuilds` one more); under vmap each member decides alone; non-finite positions rebuild nothing (as
    `needs_rebuild`); free space; the pure-JAX rebuild counts too, an overflowing one is neither taken nor
    counted; a pool's changed mask rebuilds it."""
    rng = np.random.default_rng(4)
    n, skin, side = 200, 0.2, 7.0
    x = jnp.asarray(rng.uniform(0.0, side, (n, 3)), dtype)
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=[side] * 3, dt=1e-3, skin=skin, pair_kernel="cpu")
    nb = scene.init(x).neighbors
    assert nb.cell_list_fn is not None
    update = jax.jit(lambda nb, x: jaxrot.neighbors.update(scene, nb, x))

    def moved(by):  # sphere 0 at the box's edge, then `by` further on across it (wrapped: side - by/2 -> by/2)
        y = np.asarray(nb.reference_position).copy()
        y[0] = [side - 0.5 * by, 1.0, 1.0]
        start = jnp.asarray(y, dtype)
        return start, start.at[0, 0].set(0.5 * by)

    for by, rebuilt in ((0.99 * skin / 2, False), (1.01 * skin / 2, True)):
        start, end = moved(by)
        base = jaxrot.neighbors.rebuild_now(scene, nb, start)
        assert bool(jaxrot.neighbors.needs_rebuild(scene, base, end)) is rebuilt
        new = update(base, end)
        assert int(new.rebuilds) == int(base.rebuilds) + rebuilt
        if rebuilt:
            want = jaxrot.neighbors.rebuild_now(scene, base, end)
            np.testing.assert_array_equal(np.asarray(new.reference_position), np.asarray(end))
            np.testing.assert_array_equal(np.asarray(new.idx), np.asarray(want.idx))
            np.testing.assert_array_equal(np.asarray(new.offset), np.asarray(want.offset))
        else:
            for a, b in ((new.reference_position, base.reference_position), (new.idx, base.idx)):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # under vmap: member 0 moved past skin/2, member 1 not
    start, end = moved(1.01 * skin / 2)
    base = jaxrot.neighbors.rebuild_now(scene, nb, start)
    pair = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), base)
    still = jnp.stack([end, start])
    new = jax.jit(jax.vmap(lambda nb, x: jaxrot.neighbors.update(scene, nb, x)))(pair, still)
    assert np.asarray(new.rebuilds).tolist() == [int(base.rebuilds) + 1, int(base.rebuilds)]
    np.testing.assert_array_equal(np.asarray(new.reference_position[1]), np.asarray(start))
    # positions that are not finite rebuild nothing (as needs_rebuild says), though another sphere moved far
    start, end = moved(1.01 * skin / 2)
    base = jaxrot.neighbors.rebuild_now(scene, nb, start)
    broken = end.at[1, 2].set(jnp.nan)
    assert not bool(jaxrot.neighbors.needs_rebuild(scene, base, broken))
    kept = update(base, broken)
    assert int(kept.rebuilds) == int(base.rebuilds)
    np.testing.assert_array_equal(np.asarray(kept.idx), np.asarray(base.idx))
    # free space: the same test without images
    free = jaxrot.Scene(np.full(n, 0.5), np.ones(n), dt=1e-3, skin=skin, pair_kernel="cpu")
    listed = free.init(x).neighbors
    assert listed.cell_list_fn is not None
    near, far = (jnp.asarray(listed.reference_position).at[0, 0].add(by) for by in (0.99 * skin / 2, 1.01 * skin / 2))
    step = jax.jit(lambda nb, x: jaxrot.neighbors.update(free, nb, x))
    assert int(step(listed, near).rebuilds) == int(listed.rebuilds)
    assert int(step(listed, far).rebuilds) == int(listed.rebuilds) + 1
    # the pure-JAX rebuild counts too; a rebuild that overflows is not taken, and not counted
    plain = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=[side] * 3, dt=1e-3, skin=skin, pair_kernel="jax")
    assert int(jaxrot.neighbors.rebuild_now(plain, nb, end).rebuilds) == int(nb.rebuilds) + 1
    tight = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=[side] * 3, dt=1e-3, skin=skin, capacity=4,
                         pair_kernel="cpu")
    small = tight.init(x).neighbors
    clumped = jnp.asarray(side / 2 + 0.4 * (np.asarray(x) - side / 2), dtype)
    over = jax.jit(lambda nb, x: jaxrot.neighbors.update(tight, nb, x))(small, clumped)
    assert bool(over.did_buffer_overflow) and int(over.rebuilds) == int(small.rebuilds)
    np.testing.assert_array_equal(np.asarray(over.idx), np.asarray(small.idx))
    # a pool's mask that changed rebuilds the list though nothing moved
    active = jnp.arange(n) < n - 10
    listed = jaxrot.neighbors.rebuild_now(scene, nb, x, active)
    again = jax.jit(lambda nb, x, a: jaxrot.neighbors.update(scene, nb, x, a))
    assert int(again(listed, x, active).rebuilds) == int(listed.rebuilds)
    grown = again(listed, x, jnp.ones(n, bool))
    assert int(grown.rebuilds) == int(listed.rebuilds) + 1 and bool(jnp.all(grown.active))


@needs_compiler
def test_auto_takes_the_kernel_where_it_computes_the_scene(monkeypatch):
    def kernel(**kw):
        return jaxrot.Scene([0.5, 0.5], [1.0, 1.0], dt=1e-3, box=[4.0, 4.0, 4.0], **kw).pair_kernel

    assert kernel() == "cpu" and kernel(pair_kernel="auto") == "cpu" and kernel(pair_kernel="jax") == "jax"
    assert kernel(law=jaxrot.laws.REGISTRY["gran_history"]()) == "cpu"  # jaxrot.compiled_granular
    assert kernel(law=jaxrot.laws.REGISTRY["lecture_smooth"]()) == "jax"  # no kernel for that law
    assert kernel(species=[0, 1]) == "jax"  # the lecture's law's kernel takes one material
    assert kernel(species=[0, 1], law=jaxrot.laws.REGISTRY["gran_history"]()) == "cpu"  # the granular one species
    assert kernel(lees_edwards=jaxrot.LeesEdwards(1.0)) == "jax"

    def no_compiler():
        raise compiled.KernelBuildError("no compiler here")

    monkeypatch.setattr(compiled, "check_available", no_compiler)
    with pytest.warns(RuntimeWarning, match="pure-JAX pair forces.*no compiler here.*pair_kernel='jax' silences"):
        assert kernel() == "jax"
    with pytest.raises(compiled.KernelBuildError, match="no compiler here"):
        kernel(pair_kernel="cpu")


def test_a_missing_compiler_is_named_with_the_way_out(monkeypatch):
    monkeypatch.setenv("CXX", "")
    monkeypatch.setattr(compiled.shutil, "which", lambda name: None)
    with pytest.raises(compiled.KernelBuildError, match="needs a C\\+\\+ compiler.*pair_kernel='jax'"):
        compiled._compiler()


@needs_compiler
def test_a_failing_build_reports_the_compiler_output(tmp_path):
    broken = tmp_path / "broken.cc"
    broken.write_text("this is not C++\n")
    with pytest.raises(compiled.KernelBuildError, match="building the pair kernel failed.*Compiler output"):
        compiled.build(broken, tmp_path / "cache")
    assert not list((tmp_path / "cache").glob("*.so"))  # nothing half-built left to load next time
