"""Sensitivities of ensemble means (`jaxrot.sensitivity`), against central finite differences of the mean.

One small cooling gas serves every test: 27 spheres (R = 0.5, m = 1) on a
3^3 lattice at packing fraction 0.3 in a periodic box, each displaced by
U(-0.05, 0.05), v ~ N(0, 1) (seed = member), omega = 0; k_n = 2e3, e = 0.8,
gamma_t = 20, mu = 0.3, dt = t_c / 50; the compiled pair kernel. 100 steps
are about half a collision per sphere. Everything runs in windows of 100
steps, so the whole file compiles one forward window and one reverse window
(the programs have a group's shape, one member on a CPU, whatever the
number of members).
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import ensemble, laws, sensitivity
from jaxrot.laws.base import param_names

SIDE, R, M, K_N = 3, 0.5, 1.0, 2e3
N = SIDE**3
T_C = math.pi * math.sqrt(0.5 * M / K_N)
PARAMS = jaxrot.params_from_restitution(0.8, T_C, M, M, gamma_t=20.0, mu=0.3)
SPACING = (math.pi / 6 / 0.3) ** (1 / 3)
SCENE = jaxrot.Scene(np.full(N, R), np.full(N, M), box=SIDE * SPACING, dt=T_C / 50, pair_kernel="cpu")
W = 100


def member(seed):
    grid = np.stack(np.meshgrid(*[np.arange(SIDE)] * 3, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((N, 3))
    v -= v.mean(axis=0)
    x = (grid + 0.5) * SPACING + rng.uniform(-0.05, 0.05, (N, 3))
    return SCENE.init(x, v, params=PARAMS)


MEMBERS = [member(seed) for seed in range(16)]
STATES = ensemble.stack_states(SCENE, MEMBERS)
FIRST = {b: jax.tree_util.tree_map(lambda a: a[:b], STATES) for b in (1, 4, 8)}  # the members share one capacity


def kinetic_per_sphere(state):
    """O = translational kinetic energy per sphere [energy]."""
    return jaxrot.energy(SCENE, state)["kinetic"] / N


def estimate(states, n_steps, method, **kw):
    return sensitivity.sensitivity(SCENE, states, PARAMS, n_steps, kinetic_per_sphere, method=method, window=W, **kw)


@pytest.fixture(scope="module")
def short_horizon():
    """AD and converged central differences of 8 members' mean after 200 steps (two windows)."""
    ad = estimate(FIRST[8], 200, "ad")
    fd = {h: estimate(FIRST[8], 200, "fd", wrt=("gamma_n", "gamma_t", "mu"), fd_step=h) for h in (1e-5, 1e-6)}
    return ad, fd


def test_ad_equals_the_ensemble_means_finite_difference_at_a_short_horizon(short_horizon):
    ad, fd = short_horizon
    for name in ("gamma_n", "gamma_t", "mu"):
        coarse, fine = getattr(fd[1e-5].gradient, name), getattr(fd[1e-6].gradient, name)
        assert abs(coarse - fine) < 1e-5 * abs(fine), (name, coarse, fine)  # converged in h, no event crossed
        np.testing.assert_allclose(getattr(ad.gradient, name), fine, rtol=1e-5, err_msg=name)
        # member by member too: the per-member gradient is each member's difference quotient
        np.testing.assert_allclose(getattr(ad.per_member, name), getattr(fd[1e-6].per_member, name),
                                   rtol=1e-4, atol=1e-6 * abs(fine), err_msg=name)
        per = np.asarray(getattr(ad.per_member, name))
        assert getattr(ad.gradient_se, name) == pytest.approx(per.std(ddof=1) / math.sqrt(8), rel=1e-12)
    assert ad.gradient.mu < 0 and abs(ad.gradient.mu) > 3 * ad.gradient_se.mu  # friction cools the gas
    assert np.isnan(fd[1e-6].gradient.k_n)  # not differenced: wrt named three leaves
    assert ad.value == pytest.approx(fd[1e-6].value, rel=1e-14) and ad.value < 1.5


def test_windowed_no_older_than_its_age_is_reverse_mode_and_its_jackknife_the_standard_error(short_horizon):
    ad = short_horizon[0]  # 200 steps
    windowed = estimate(FIRST[8], 200, "windowed", age=2)  # every source younger than 2 windows: exact
    assert list(windowed.steps) == [100, 200]
    for name in param_names(PARAMS):
        assert getattr(windowed.gradient, name) == pytest.approx(getattr(ad.gradient, name), rel=1e-12, abs=1e-300)
        # the jackknife of a mean is its standard error
        assert getattr(windowed.gradient_se, name) == pytest.approx(getattr(ad.gradient_se, name), rel=1e-10)
    # projected at once (age 1): the chain through the slow variables, close to it but not equal
    chained = estimate(FIRST[8], 200, "windowed", age=1)
    assert chained.gradient.mu != ad.gradient.mu
    assert abs(chained.gradient.mu - ad.gradient.mu) < 0.2 * abs(ad.gradient.mu)
    assert chained.gradient_at_steps["mu"][0] == windowed.gradient_at_steps["mu"][0]  # one window: no chain yet
    one_link = estimate(FIRST[8], 200, "windowed", links=[200], age=1)  # a link of both windows: no chain
    assert list(one_link.steps) == [200] and one_link.gradient.mu == pytest.approx(ad.gradient.mu, rel=1e-12)


@pytest.fixture(scope="module")
def long_horizon():
    """16 members, 800 steps (a few collisions per sphere)."""
    return estimate(STATES, 800, "windowed"), estimate(STATES, 800, "fd", wrt="mu", fd_step=0.05)


def test_windowed_agrees_with_the_finite_difference_along_the_run(long_horizon):
    windowed, fd = long_horizon
    assert list(windowed.steps) == list(range(100, 801, 100)) == list(fd.steps)
    for i in (1, 3, 7):  # 200, 400, 800 steps
        w, w_se = windowed.gradient_at_steps["mu"][i], windowed.gradient_se_at_steps["mu"][i]
        f, f_se = fd.gradient_at_steps["mu"][i], fd.gradient_se_at_steps["mu"][i]
        assert abs(w - f) < 2 * math.hypot(w_se, f_se), (windowed.steps[i], w, w_se, f, f_se)
        assert w < 0 and abs(w) > 4 * w_se
    assert windowed.gradient.mu == windowed.gradient_at_steps["mu"][-1]
    assert windowed.value == pytest.approx(fd.value, rel=1e-14)


def test_any_law_s_parameters_hertz_mindlin_with_its_tangential_history():
    """The estimators take the scene's law's own parameters: Hertz-Mindlin with a Mindlin spring (a
    per-contact history in the state, carried through every window's reverse pass); AD = converged FD. On the
    default path, the compiled kernel (its derivatives the reference's, by a custom_jvp:
    this is also the check of that wiring through a run)."""
    law, params = laws.from_lammps("hertz/material 1e5 0.5 0.3 tangential mindlin NULL 1.0 0.3")
    t_c = law.contact_duration(params, M, M, R, R)
    scene = jaxrot.Scene(np.full(N, R), np.full(N, M), box=SIDE * SPACING, dt=float(t_c) / 50, law=law)
    assert scene.pair_kernel == "cpu"
    grid = np.stack(np.meshgrid(*[np.arange(SIDE)] * 3, indexing="ij"), -1).reshape(-1, 3)
    states = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        v = rng.standard_normal((N, 3))
        states.append(scene.init((grid + 0.5) * SPACING + rng.uniform(-0.05, 0.05, (N, 3)), v - v.mean(0),
                                 params=params))
    states = ensemble.stack_states(scene, states)
    kinetic = lambda s: jaxrot.energy(scene, s)["kinetic"] / N  # noqa: E731
    run = lambda method, **kw: sensitivity.sensitivity(scene, states, params, 200, kinetic, method=method,  # noqa: E731
                                                       window=W, **kw)
    ad = run("ad")
    # steps 1e-4 and 1e-5: the central difference's truncation error is below 1e-7 here, and roundoff takes
    # over below (measured: at 1e-6 the damp difference moves by 5e-6 of itself with the forces' summation
    # order, pure JAX against the compiled kernel; at 1e-4 both are within 8e-8 of AD)
    fd = {h: run("fd", wrt=("damp", "mu"), fd_step=h) for h in (1e-4, 1e-5)}
    assert type(ad.gradient) is type(params) and param_names(ad.gradient) == param_names(params)
    for name in ("damp", "mu"):
        accurate, finer = getattr(fd[1e-4].gradient, name), getattr(fd[1e-5].gradient, name)
        assert abs(accurate - finer) < 1e-5 * abs(finer), (name, accurate, finer)  # converged, no event crossed
        np.testing.assert_allclose(getattr(ad.gradient, name), accurate, rtol=1e-6, err_msg=name)
    assert ad.gradient.mu < 0 and ad.gradient.damp < 0  # friction and damping cool the gas
    assert np.isnan(fd[1e-5].gradient.kn) and "kn" in str(ad) and "damp" in str(ad)
    # the windowed sources, each window's own pulled back through the history, sum to reverse mode
    windowed = run("windowed", age=2)
    for name in ("damp", "kt", "mu"):
        assert getattr(windowed.gradient, name) == pytest.approx(getattr(ad.gradient, name), rel=1e-10)


def test_the_gradient_horizon_of_a_small_gas():
    hz = sensitivity.gradient_horizon(SCENE, FIRST[8], PARAMS, 1600, kinetic_per_sphere, wrt="mu", window=W,
                                      horizons=(100, 1600), fd_step=0.05)
    assert list(hz.steps) == [100, 1600]
    # 100 steps: AD is each member's difference quotient (nearly linear at h = 0.05 mu): the same spread
    assert abs(hz.ad_se[0] / hz.fd_se[0] - 1) < 0.2
    # 1600 steps (several collisions per sphere): AD is noise around the mean's derivative, FD is not
    relative_spread = hz.ad_std / np.abs(hz.fd)
    assert relative_spread[1] > 5 * relative_spread[0] and relative_spread[1] > 5, relative_spread
    assert hz.ad_se[1] > 2 * hz.fd_se[1]
    assert 100 <= hz.horizon < 1600
    assert "| 1600 |" in hz.table() and f"{hz.horizon} steps" in str(hz)


def test_standard_errors_shrink_with_the_members(long_horizon):
    few, many = estimate(FIRST[4], W, "ad"), estimate(STATES, W, "ad")
    ratio = many.gradient_se.mu / few.gradient_se.mu  # 1/sqrt(4) = 0.5 expected
    assert 0.25 < ratio < 0.8, ratio
    assert abs(many.gradient.mu - few.gradient.mu) < 3 * few.gradient_se.mu
    # the windowed chain up to 400 steps does not depend on the windows after it (the fixture ran 800)
    alone = estimate(STATES, 400, "windowed")
    assert alone.gradient.mu == pytest.approx(long_horizon[0].gradient_at_steps["mu"][3], rel=1e-12)
    assert alone.gradient_se.mu == pytest.approx(long_horizon[0].gradient_se_at_steps["mu"][3], rel=1e-10)
    # and its jackknife shrinks with the members (age 2: links short enough for 4 members' spread to tell)
    few, many = estimate(FIRST[4], 400, "windowed", age=2), estimate(STATES, 400, "windowed", age=2)
    assert 0.25 < many.gradient_se.mu / few.gradient_se.mu < 0.8, (many.gradient_se.mu, few.gradient_se.mu)
    assert abs(many.gradient.mu - few.gradient.mu) < 3 * few.gradient_se.mu


@pytest.mark.parametrize("age", [1, 2, 3])
def test_the_aged_chain_reproduces_a_linear_slow_map(age):
    """Y_{k+1} = a Y_k + b p per member, observable O = c Y: d<O_n>/dp = c b (1 + a + ... + a^(n-1)),
    whatever the age at which a source is projected (a linear map is all slow variable)."""
    a, b, c, k = 0.7, 2.0, 3.0, 5
    lift_jac = np.full((k, 1, 1), 0.4)  # dY/dlam of the lift: the chain divides it out
    g = np.zeros((k, age, 2, 1))  # (K, A, C = 2, P = 1): the source of window n - j seen at s_n
    for n in range(1, k + 1):
        for j in range(1, min(age, n) + 1):
            g[n - 1, j - 1, :, 0] = [a ** (j - 1) * b, c * a ** (j - 1) * b]
    h = np.tile(np.array([[[a * 0.4], [c * a * 0.4]]]), (k, 1, 1))  # d(Y, O)/dlam = dY_end/dY_start * dY/dlam
    out = sensitivity.chain_aged(g, h, lift_jac, m=1)
    want = [c * b * sum(a**j for j in range(n)) for n in range(1, k + 1)]
    np.testing.assert_allclose(out[:, 1, 0], want, rtol=1e-13)


BAD = [
    (dict(method="lss"), r"method = 'lss'; choose one of \('ad', 'windowed', 'fd'\)"),
    (dict(n_steps=250), r"n_steps = 250 is not a multiple of window = 100; use e.g. n_steps = 200"),
    (dict(n_steps=0), r"n_steps = 0; give a whole number >= 1"),
    (dict(window=0), r"window = 0; give a whole number >= 1"),
    (dict(states=MEMBERS[0]), r"states.x has shape \(27, 3\); this scene of 27 spheres needs a batch of members"),
    (dict(states=FIRST[1]), "states hold 1 member; give at least 2"),
    (dict(states=np.zeros((4, N, 3))), "states is a ndarray; give a batched State"),
    (dict(states=FIRST[4].replace(error=np.array([0, 0, jaxrot.errors.NEIGHBOR_OVERFLOW, 0], np.int32))),
     r"member 2 carries error flags \(.*neighbour"),
    (dict(params=laws.from_lammps("hooke 2e3 1 tangential linear_nohistory 0 0.3")[1]),
     r"params is a GranularParams; this scene's law SpringDashpotHaffWerner takes ContactParams\(k_n=..."),
    (dict(params=jaxrot.ContactParams(k_n=K_N, mu=np.full(4, 0.3))),
     r"params.mu has shape \(4,\); give scalars"),
    (dict(observable=lambda s: s.v), r"observable returned \(27, 3\) for one member's state; it must return a scalar"),
    (dict(method="fd", wrt="friction"), r"wrt names 'friction'; choose among \('k_n', 'gamma_n', 'gamma_t', 'mu'\)"),
    (dict(method="fd", fd_step=0.0), r"fd_step = 0.0; give the relative finite-difference step"),
    (dict(group_size=3), "group_size = 3 does not divide the 4 members"),
    (dict(age=0), "age = 0; give a whole number >= 1"),
    (dict(links=3), "links = 3: give a whole number of windows per link that divides the 2 windows of 100 steps"),
    (dict(links=[100, 150]), r"links = \[100, 150\]: the end steps must increase, be multiples of window = 100"),
    (dict(slow=(lambda s: s.v, None)), "slow is a tuple; give a SlowVariables"),
    (dict(links=[100.5, 200]), r"links = \[100.5, 200\]; give an int \(windows per link\) or a sequence of end steps"),
    (dict(method="fd", wrt=3), r"wrt = 3; give a field name or a sequence of them"),
    (dict(method="fd", wrt="mu", params=jaxrot.ContactParams(k_n=K_N, gamma_n=4.0, gamma_t=20.0, mu=0.0)),
     r"the central difference in mu = 0 steps to -0.05 and 0.05, outside its domain \(mu >= 0\)"),
]


@pytest.mark.parametrize("change, match", BAD, ids=[m[:30] for _, m in BAD])
def test_bad_inputs_are_refused_with_advice(change, match):
    kw = dict(scene=SCENE, states=FIRST[4], params=PARAMS, n_steps=200, observable=kinetic_per_sphere,
              method="windowed", window=W)
    kw.update(change)
    with pytest.raises(ValueError, match=match):
        sensitivity.sensitivity(**kw)


def test_windowed_is_reverse_mode_up_to_its_age_along_a_longer_run(short_horizon):
    """Four links, age 2: the estimates at the first two link ends hold every source exactly (they
    equal reverse mode there); later ones chain the older sources through the slow variables."""
    ad_200 = short_horizon[0]
    ad_100 = estimate(FIRST[8], 100, "ad")
    windowed = estimate(FIRST[8], 400, "windowed", age=2)
    for name in param_names(PARAMS):
        at = windowed.gradient_at_steps[name]
        assert at[0] == pytest.approx(getattr(ad_100.gradient, name), rel=1e-12, abs=1e-300), name
        assert at[1] == pytest.approx(getattr(ad_200.gradient, name), rel=1e-12, abs=1e-300), name
    assert np.all(np.isfinite(windowed.gradient_at_steps["mu"])) and windowed.gradient.mu < 0


def test_gradient_horizon_refuses_bad_horizons():
    kw = dict(window=W, wrt="mu")
    with pytest.raises(ValueError, match="horizon 150 must be a multiple of window = 100 and at most n_steps = 200"):
        sensitivity.gradient_horizon(SCENE, FIRST[4], PARAMS, 200, kinetic_per_sphere, horizons=(100, 150), **kw)
    with pytest.raises(ValueError, match=r"wrt = \('mu', 'k_n'\); name one leaf"):
        sensitivity.gradient_horizon(SCENE, FIRST[4], PARAMS, 200, kinetic_per_sphere, wrt=("mu", "k_n"), window=W)
    with pytest.raises(ValueError, match=r"wrt = None; name one leaf among \("):  # no default names a law's field
        sensitivity.gradient_horizon(SCENE, FIRST[4], PARAMS, 200, kinetic_per_sphere, window=W)
    with pytest.raises(ValueError, match="spread_factor = 0.5; give a number >= 1"):
        sensitivity.gradient_horizon(SCENE, FIRST[4], PARAMS, 200, kinetic_per_sphere, spread_factor=0.5, **kw)
    with pytest.raises(ValueError, match="horizons is empty; give at least one horizon"):
        sensitivity.gradient_horizon(SCENE, FIRST[4], PARAMS, 200, kinetic_per_sphere, horizons=(), **kw)


def kinetic_energies(state):
    """O = (translational, rotational) kinetic energy per sphere [energy]: two observables at once."""
    return jnp.stack([0.5 * M * jnp.sum(state.v**2), 0.5 * jnp.sum(SCENE.inertia[:, None] * state.omega**2)]) / N


def test_fit_ensemble_mean_recovers_restitution_damping_and_friction_from_cooling_curves():
    """gamma_n and mu, each started 30 % off, from the ensemble-mean translational and rotational kinetic
    energies along 400 steps of the 16 members at the true values (the members are the data's: common random
    numbers, so the fit's limit is the truth; the windowed Jacobian only decides how fast it gets there)."""
    from jaxrot import calibrate

    steps, target, _ = sensitivity.ensemble_mean(SCENE, STATES, PARAMS, 400, kinetic_energies, window=W)
    assert list(steps) == [100, 200, 300, 400] and target.shape == (4, 2)
    assert np.all(np.diff(target[:, 0]) < 0) and np.all(target[:, 1] > 0)  # it cools, and friction spins it
    # the vector observable's estimate is each of its components' own
    both = estimate(FIRST[4], 200, "windowed", age=1)
    two = sensitivity.sensitivity(SCENE, FIRST[4], PARAMS, 200, kinetic_energies, method="windowed", window=W, age=1)
    assert two.gradient.mu.shape == (2,) and two.gradient_at_steps["mu"].shape == (2, 2)
    np.testing.assert_allclose(two.gradient_at_steps["mu"][:, 0], both.gradient_at_steps["mu"], rtol=1e-12)
    truth = {"gamma_n": float(PARAMS.gamma_n), "mu": float(PARAMS.mu)}
    guess = {"gamma_n": 1.3 * truth["gamma_n"], "mu": 0.7 * truth["mu"]}
    result = calibrate.fit_ensemble_mean(SCENE, STATES, PARAMS, 400, kinetic_energies, target, guess,
                                         window=W, gradient_states=FIRST[8], noise_stop=0.0)
    assert result.converged, result.reason
    for name in truth:  # measured: 1.1e-4 and 1.4e-4 off
        assert result.params[name] == pytest.approx(truth[name], rel=1e-3), (name, result.params)
    assert result.jacobians == 1 and result.forward_runs <= 6, (result.jacobians, result.forward_runs)
    losses = [h["loss"] for h in result.history if h["kind"] == "forward"]
    assert losses[0] > 1e-2 and result.loss < 1e-6 * losses[0]
    with pytest.raises(ValueError, match="guess names 'friction'; choose among"):
        calibrate.fit_ensemble_mean(SCENE, STATES, PARAMS, 400, kinetic_energies, target, {"friction": 0.3})
    with pytest.raises(ValueError, match=r"guess\['mu'\] = 0.0; give a finite value > 0"):
        calibrate.fit_ensemble_mean(SCENE, STATES, PARAMS, 400, kinetic_energies, target, {"mu": 0.0})
    with pytest.raises(ValueError, match=r"target has shape \(3, 2\); give the observed mean at every window"):
        calibrate.fit_ensemble_mean(SCENE, STATES, PARAMS, 400, kinetic_energies, target[:3], guess)
    for change, match in ((dict(n_steps=450), "n_steps = 450 is not a multiple of window = 100"),
                          (dict(n_steps=400.0), r"n_steps = 400.0; give an int > 0"),
                          (dict(max_iter=0), "max_iter = 0; give an int >= 1"),
                          (dict(rtol=-1.0), r"rtol = -1.0; give a finite value > 0"),
                          (dict(age=0), r"age = 0; give an int >= 1"),
                          (dict(method="lss"), r"method = 'lss'; choose one of"),
                          (dict(scale=np.ones(3)), r"scale has shape \(3,\); give target's shape \(4, 2\)"),
                          (dict(noise_stop=-1.0), r"noise_stop = -1.0; give a finite number >= 0"),
                          (dict(target_se=np.ones(3)), r"target_se has shape \(3,\); give target's shape"),
                          (dict(target_se=-1.0), "target_se must be finite and >= 0")):
        kw = dict(n_steps=400, window=W) | change
        with pytest.raises(ValueError, match=match):
            calibrate.fit_ensemble_mean(SCENE, STATES, PARAMS, observable=kinetic_energies, target=target,
                                        guess=guess, **kw)


def _noisy_fit_data():
    """The data of the two noise tests: the cooling curves of 64 members (seeds 1000..1063), their mean and
    its standard error, the guess (30 % off) and the fit (method "fd", max_iter 30) for a model ensemble."""
    from jaxrot import calibrate

    data = ensemble.stack_states(SCENE, [member(seed) for seed in range(1000, 1064)])
    _, values = sensitivity.member_values(SCENE, data, PARAMS, 400, kinetic_energies, window=W)
    target, target_se = values.mean(axis=1), values.std(axis=1, ddof=1) / math.sqrt(64)
    guess = {"gamma_n": 1.3 * float(PARAMS.gamma_n), "mu": 1.3 * float(PARAMS.mu)}
    fit = functools.partial(calibrate.fit_ensemble_mean, SCENE, base=PARAMS, n_steps=400, observable=kinetic_energies,
                            target=target, guess=guess, window=W, method="fd", max_iter=30)
    return target_se, guess, fit


def test_fit_ensemble_mean_stops_at_the_noise_of_the_model_s_and_the_data_s_means():
    """gamma_n and mu from the cooling curves (translational and rotational) of 64 members, fitted to data
    from 64 others: with the data's standard error and the default noise_stop the fit stops at the noise in
    fewer runs than without the stop (measured 7 against 13), with a larger standard error than the model's
    noise alone gives, and the truth within 4 of them (measured 2.8 for mu: this data ensemble's rotational
    energy lies about 2 of its standard errors low). That the standard errors are the fits' scatter: the
    slow test below."""
    target_se, guess, fit = _noisy_fit_data()
    model = ensemble.stack_states(SCENE, [member(100 + i) for i in range(64)])
    exact = fit(model, target_se=target_se, noise_stop=0.0, max_iter=12)  # measured: 13 runs, max_iter
    noisy = fit(model, target_se=target_se)
    alone = fit(model)
    assert noisy.reason == "noise" and noisy.converged and noisy.forward_runs < exact.forward_runs
    for name in guess:
        assert noisy.params_se[name] > alone.params_se[name] > 0  # the data's noise adds to the model's
        assert abs(noisy.params[name] - getattr(PARAMS, name)) < 4 * noisy.params_se[name], (name, noisy.params)


@pytest.mark.slow
def test_fit_ensemble_mean_s_standard_errors_are_the_scatter_of_independent_fits():
    """Eight model ensembles of 64 members (seeds 100 + 64 k + i) each fitted to the same data (target_se 0,
    noise_stop 0.25: each to within a quarter of its noise of its own ensemble's minimum): their fitted
    values scatter as the reported params_se says, std / mean se measured 1.08 (gamma_n) and 0.80 (mu); for
    eight fits 98 % of such ratios lie in 0.42-1.62 if the standard error is right, asserted 0.4-1.8.
    75 s on one core: slow."""
    _, guess, fit = _noisy_fit_data()
    fits = [fit(ensemble.stack_states(SCENE, [member(100 + 64 * k + i) for i in range(64)]), noise_stop=0.25)
            for k in range(8)]
    for name in guess:
        values, ses = (np.array([getattr(r, what)[name] for r in fits]) for what in ("params", "params_se"))
        ratio = values.std(ddof=1) / ses.mean()
        assert 0.4 < ratio < 1.8, (name, ratio, values, ses)


@pytest.mark.parametrize("method", ["fd", "ad"])
def test_fit_ensemble_mean_with_other_jacobians_recovers_the_same_values(method):
    """method="fd" (where no slow variables carry the response: a central difference of the gradient
    members' mean) and "ad" (within the horizon: one residual per observable, at n_steps, whatever the
    window): the same fit; with the data's own members its limit is the truth too."""
    from jaxrot import calibrate

    _, target, _ = sensitivity.ensemble_mean(SCENE, STATES, PARAMS, 400, kinetic_energies, window=W)
    truth = {"gamma_n": float(PARAMS.gamma_n), "mu": float(PARAMS.mu)}
    guess = {"gamma_n": 1.3 * truth["gamma_n"], "mu": 0.7 * truth["mu"]}
    result = calibrate.fit_ensemble_mean(SCENE, STATES, PARAMS, 400, kinetic_energies, target, guess,
                                         window=W, gradient_states=FIRST[8], method=method, noise_stop=0.0)
    assert result.converged, result.reason
    for name in truth:
        assert result.params[name] == pytest.approx(truth[name], rel=1e-3), (name, result.params)
    assert result.jacobians <= 2, result.jacobians
    if method == "ad":  # one observable cannot fix two values, and says so
        with pytest.raises(ValueError, match=r"1 residual\(s\) for 2 fitted values \('gamma_n', 'mu'\)"):
            calibrate.fit_ensemble_mean(SCENE, STATES, PARAMS, 400, kinetic_per_sphere, target[:, 0], guess,
                                        window=W, method="ad")
    else:  # a bad step is refused before any run
        with pytest.raises(ValueError, match="fd_step = 0.0"):
            calibrate.fit_ensemble_mean(SCENE, STATES, PARAMS, 400, kinetic_energies, target, guess,
                                        window=W, method="fd", fd_step=0.0)


def test_a_member_that_raises_a_flag_stops_the_estimate_with_its_last_good_state():
    x = np.asarray(MEMBERS[1].x).copy()
    x[1] = x[0] + [0.02, 0.0, 0.0]  # two spheres started almost on top of each other: the overlap guard trips
    states = ensemble.stack_states(SCENE, [MEMBERS[0], SCENE.init(x, np.asarray(MEMBERS[1].v), params=PARAMS)])
    with pytest.raises(jaxrot.SimulationError, match=r"ensemble member 1 raised a flag within the first 100 steps: "
                       r"simulation stopped at step \d+ .*overlapped.*start them apart") as info:
        sensitivity.sensitivity(SCENE, states, PARAMS, W, kinetic_per_sphere, method="fd", wrt="mu", window=W)
    assert info.value.state.x.shape == (N, 3) and info.value.error & jaxrot.errors.FATAL


def test_members_that_start_in_contact_run_from_their_own_parameters_forces():
    """Eight spheres pressed into a floor at t = 0 (each starts 2 % of R into it): their first forces are
    k_n's. Every run starts from the forces of the parameters it runs at (`jaxrot.initial.with_forces`), so
    the estimate's difference equals members built by scene.init at k_n +- h (to roundoff), and reverse
    mode includes d F(t = 0) / d k_n: AD equals the converged central difference."""
    floor = jaxrot.Plane((0, 0, 0), (0, 0, 1))
    scene = jaxrot.Scene(np.full(8, R), np.full(8, M), walls=[floor], gravity=(0, 0, -1.0), dt=T_C / 50)
    grid = np.stack(np.meshgrid(np.arange(4), np.arange(2), indexing="ij"), -1).reshape(-1, 2) * 1.2

    def members(params):
        out = []
        for seed in range(4):
            rng = np.random.default_rng(seed)
            x = np.column_stack([grid + rng.uniform(-0.05, 0.05, grid.shape), np.full(8, 0.98 * R)])
            out.append(scene.init(x, params=params))
        return ensemble.stack_states(scene, out)

    height = lambda s: jnp.mean(s.x[:, 2])  # noqa: E731
    states, h = members(PARAMS), 1e-3 * float(PARAMS.k_n)
    ad = sensitivity.sensitivity(scene, states, PARAMS, W, height, method="ad", window=W)
    fd = sensitivity.sensitivity(scene, states, PARAMS, W, height, method="fd", wrt="k_n", fd_step=1e-3, window=W)
    rebuilt = [sensitivity.ensemble_mean(scene, members(p), p, W, height, window=W)[1][-1]
               for p in (dataclasses.replace(PARAMS, k_n=PARAMS.k_n + s * h) for s in (1, -1))]
    np.testing.assert_allclose(fd.gradient.k_n, (rebuilt[0] - rebuilt[1]) / (2 * h), rtol=1e-9)
    assert abs(fd.gradient.k_n) > 1e-7
    np.testing.assert_allclose(ad.gradient.k_n, fd.gradient.k_n, rtol=1e-4)


def test_fit_ensemble_mean_shortens_a_step_whose_run_fails_and_stalls_when_every_one_does(monkeypatch):
    """A trial whose run fails (a flag, or values the law refuses: here a stand-in that raises) scores an
    infinite loss, is kept in the history with its error, and the next trial is a shorter step from the same
    values; the fit still reaches the truth. If every trial fails the fit stops 'stalled', not converged,
    at its guess."""
    from jaxrot import calibrate

    real = sensitivity.member_values
    _, target, _ = sensitivity.ensemble_mean(SCENE, FIRST[4], PARAMS, 2 * W, kinetic_energies, window=W)
    truth = {"gamma_n": float(PARAMS.gamma_n), "mu": float(PARAMS.mu)}
    guess = {"gamma_n": 1.3 * truth["gamma_n"], "mu": 0.7 * truth["mu"]}

    def failing(calls):  # the forward runs numbered in `calls` (0: the guess's own) raise
        count = []

        def run(scene, states, params, *a, **kw):
            count.append(None)
            if len(count) - 1 in calls:
                raise ValueError("these values are refused (a stand-in for a flag or the law's domain)")
            return real(scene, states, params, *a, **kw)

        return run

    fit = lambda: calibrate.fit_ensemble_mean(SCENE, FIRST[4], PARAMS, 2 * W, kinetic_energies,  # noqa: E731
                                              target, guess, window=W, noise_stop=0.0)
    monkeypatch.setattr(sensitivity, "member_values", failing({1}))
    result = fit()
    trials = [h for h in result.history if h["kind"] == "forward"]
    assert "error" in trials[1] and trials[1]["loss"] == math.inf and "refused" in trials[1]["error"]
    assert all("error" not in h for h in trials[2:])
    step = lambda h: max(abs(math.log(h["params"][k] / guess[k])) for k in guess)  # noqa: E731
    assert step(trials[2]) < step(trials[1])  # the same direction, damped: shorter
    assert result.converged, result.reason
    for name in truth:
        assert result.params[name] == pytest.approx(truth[name], rel=1e-3), (name, result.params)

    monkeypatch.setattr(sensitivity, "member_values", failing(set(range(1, 100))))
    result = fit()
    assert result.reason == "stalled" and not result.converged and result.params == guess
    assert result.jacobians == 1 and all("error" in h for h in result.history[2:])
