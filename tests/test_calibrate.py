"""Calibration with jaxrot.calibrate: recovering known parameters from jaxrot's own synthetic data.

Each worked case generates noise-free observations from known true parameters,
starts the fit at least 30% off, and asserts the truth is recovered to 1%
(in practice to ~1e-6 or better: the loss is exactly 0 at the truth). With 2%
Gaussian noise on the observations (fixed seeds) the fit reports Gauss-Newton
standard errors, and the truth must lie within 3 of them.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import calibrate

R, M, G = 0.5, 1.0, 9.81


def replace(p, **kw):
    return dataclasses.replace(p, **kw)


def assert_recovers(result, truth, rel=0.01):
    for name, value in truth.items():
        got = result.params[name]
        assert got == pytest.approx(value, rel=rel), f"{name}: fitted {got}, true {value} ({result.reason})"


def noisy(values, rel, seed):
    """values * (1 + rel * N(0, 1)), independent per entry."""
    rng = np.random.default_rng(seed)
    values = np.asarray(values)
    return values * (1.0 + rel * rng.standard_normal(values.shape))


# ---- case 1: gamma_n (and restitution) from the heights of successive bounces ----------

K1 = 1e3
T_C1 = math.pi * math.sqrt(M / K1)
# The step on which a contact begins shifts as gamma_n changes, and the dashpot's jump
# at onset (-gamma_n v_n for a whole step) makes the bounce heights piecewise smooth,
# with jumps ~ gamma_n dt / m. They leave spurious minima near the truth: measured, with
# k_n = 1e4, a minimum 1.9% off at dt = t_c/50 and none within 1e-9 at t_c/200; with
# k_n = 1e3 and t_c/200 (4x fewer steps, used here) one 0.3% off. Hence rel=1e-2 below,
# the criterion; the smooth law's smooth_onset removes the jumps.
DT1 = T_C1 / 200
N_BOUNCES, EVERY1 = 5, 10
N1 = 5600  # 2.8 s: five bounces and part of the sixth flight even at 30% less damping
BOUNCE_SCENE = jaxrot.Scene([R], [M], walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], gravity=(0, 0, -G), dt=DT1)
TRUE1 = jaxrot.params_from_restitution(0.8, T_C1, M)


def bounce_heights(final, traj):
    """Heights of the sphere's bottom at the apex of each of the first N_BOUNCES rebounds.

    In flight, z + v_z^2 / 2g is the apex height exactly (velocity Verlet is exact
    under constant gravity), so each flight's frames are averaged; flights are
    told apart by counting contact onsets (z < R) in the sphere's own frames.
    """
    z, v_z = traj.x[:, 0, 2], traj.v[:, 0, 2]
    apex = z + v_z**2 / (2 * G) - R
    contact = z < R
    onset = contact & ~jnp.concatenate([jnp.zeros(1, bool), contact[:-1]])
    flight_no = jnp.cumsum(onset)
    use = ~contact & (flight_no >= 1) & (flight_no <= N_BOUNCES)
    total = jax.ops.segment_sum(jnp.where(use, apex, 0.0), flight_no, num_segments=N_BOUNCES + 1)
    count = jax.ops.segment_sum(use.astype(apex.dtype), flight_no, num_segments=N_BOUNCES + 1)
    return (total / jnp.maximum(count, 1.0))[1:]


def bounce_data(params):
    state = BOUNCE_SCENE.init([[0.0, 0.0, R + 0.5]], params=params)
    final, traj = jaxrot.run(BOUNCE_SCENE, state, params, N1, record_every=EVERY1)
    return state, np.asarray(bounce_heights(final, traj))


def test_gamma_n_from_bounce_heights():
    state, heights = bounce_data(TRUE1)
    assert np.all(np.diff(heights) < 0) and heights[-1] > 0.02  # five real, decaying bounces
    residuals = calibrate.observable_residuals(BOUNCE_SCENE, state, N1, bounce_heights, heights, record_every=EVERY1)
    guess = {"gamma_n": 0.7 * float(TRUE1.gamma_n)}
    result = calibrate.fit(calibrate.mean_squared(residuals), TRUE1, guess, loss_tol=1e-24)
    print(f"\n  gamma_n: true {TRUE1.gamma_n:.6f}, guess {guess['gamma_n']:.6f}, fitted {result.params['gamma_n']:.8f} "
          f"in {result.n_iter} iterations ({result.reason})")
    assert result.converged
    assert_recovers(result, {"gamma_n": float(TRUE1.gamma_n)}, rel=1e-2)
    losses = [h["loss"] for h in result.history]
    assert losses[-1] < 1e-3 * losses[0]


def test_restitution_with_noise_within_three_sigma():
    """Fit e (a sigmoid keeps it in (0, 1)) at fixed t_c, from bounce heights with 2% noise."""
    state, heights = bounce_data(TRUE1)
    observed = noisy(heights, 0.02, seed=1)
    # residuals relative to 2% of each height: noise = 1 in these units
    residuals = calibrate.observable_residuals(
        BOUNCE_SCENE, state, N1, bounce_heights, observed, record_every=EVERY1, scale=0.02 * observed
    )
    to_params = calibrate.restitution_params(T_C1, M)
    result = calibrate.fit(
        calibrate.mean_squared(residuals), TRUE1, {"restitution": 0.55}, to_params=to_params, max_iter=40, patience=5
    )
    unc = calibrate.gauss_newton_uncertainty(residuals, result, noise=1.0)
    e, sigma = result.params["restitution"], unc["std"]["restitution"]
    print(f"\n  restitution: true 0.8, fitted {e:.5f} +- {sigma:.5f} (2% noise on {len(heights)} heights, "
          f"{result.reason} after {result.n_iter} iterations)")
    # the noisy loss is rough at the 1e-3 level in e (contact onsets move across steps), so
    # L-BFGS may stall rather than meet rtol; it must not run to max_iter
    assert result.reason in ("loss_tol", "rtol", "gtol", "stalled")
    assert 0 < sigma < 0.01  # five heights at 2% pin e to better than a percent
    assert abs(e - 0.8) < 3 * sigma


# ---- case 2: mu from oblique sphere-wall impacts ----------------------------------------

K2 = 1e4
T_C2 = math.pi * math.sqrt(M / K2)
DT2 = T_C2 / 100
N2 = 200  # 0.063 s: every impact is over (contact ~ t_c = 0.031 s after ~0.01 s of approach)
TRUE2 = replace(jaxrot.params_from_restitution(0.7, T_C2, M), gamma_t=50.0, mu=0.3)
# (v_t, v_n): mu (1 + e) v_n < 2/7 v_t slides throughout (v_t / v_n > 1.8); the others end rolling
IMPACTS = np.array([[3.0, 1.0], [2.0, 1.0], [1.5, 0.8], [0.5, 1.0]])
WALL_SCENE = jaxrot.Scene(
    np.full(len(IMPACTS), R), np.full(len(IMPACTS), M), walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], dt=DT2
)


def impacts_state(params):
    n = len(IMPACTS)
    x = np.stack([3.0 * np.arange(n), np.zeros(n), R + 0.01 + 0.0013 * np.arange(n)], axis=1)
    v = np.stack([IMPACTS[:, 0], np.zeros(n), -IMPACTS[:, 1]], axis=1)
    return WALL_SCENE.init(x, v, params=params)


def rebound(final):
    """Rebound velocity (v_x, v_z) and spin omega_y of every sphere after its impact, (N, 3)."""
    return jnp.stack([final.v[:, 0], final.v[:, 2], final.omega[:, 1]], axis=1)


@pytest.mark.slow  # outside CI's budget: mu is fitted in CI by the incline fits and `jaxrot calibrate` (test_cli)
def test_mu_from_oblique_wall_impacts():
    state = impacts_state(TRUE2)
    final, traj = jaxrot.run(WALL_SCENE, state, TRUE2, N2, record_every=1)
    observed = np.asarray(rebound(final))
    assert np.all(observed[:, 1] > 0) and np.all(np.asarray(final.x[:, 2]) > R)  # all rebounded and left the wall
    stats = calibrate.slip_statistics(WALL_SCENE, traj, TRUE2)
    print(f"\n  impacts: {stats['sliding']} of {stats['contact_steps']} contact-steps slide "
          f"({stats['sliding_fraction']:.2f})")
    assert 0.3 < stats["sliding_fraction"] < 0.95  # mu is identifiable, and some impacts end sticking
    residuals = calibrate.observable_residuals(WALL_SCENE, state, N2, rebound, observed)
    result = calibrate.fit(calibrate.mean_squared(residuals), TRUE2, {"mu": 0.2}, loss_tol=1e-26)
    print(f"  mu: true 0.3, guess 0.2, fitted {result.params['mu']:.10f} ({result.reason}, {result.n_iter} iterations)")
    assert_recovers(result, {"mu": 0.3}, rel=1e-6)

    # 2% noise on every rebound component: Gauss-Newton error with the noise estimated from the residuals
    noisy_obs = noisy(observed, 0.02, seed=2)
    residuals = calibrate.observable_residuals(WALL_SCENE, state, N2, rebound, noisy_obs, scale=0.02 * np.abs(noisy_obs))
    result = calibrate.fit(calibrate.mean_squared(residuals), TRUE2, {"mu": 0.2})
    unc = calibrate.gauss_newton_uncertainty(residuals, result, noise=1.0)
    mu, sigma = result.params["mu"], unc["std"]["mu"]
    print(f"  mu with 2% noise: {mu:.5f} +- {sigma:.5f}")
    assert 0 < sigma < 0.03
    assert abs(mu - 0.3) < 3 * sigma


# ---- case 3: mu and gamma_t from a sphere sliding then rolling down an incline ----------

K3 = 1e4
T_C3 = math.pi * math.sqrt(M / K3)
DT3 = T_C3 / 50
THETA = math.radians(20)
NORMAL3 = np.array([math.sin(THETA), 0.0, math.cos(THETA)])
DOWNHILL = np.array([math.cos(THETA), 0.0, -math.sin(THETA)])
N3, EVERY3 = 1000, 10  # 0.63 s: ~0.25 s of Coulomb sliding, then the viscous approach to rolling
INCLINE_SCENE = jaxrot.Scene(
    [R], [M], walls=[jaxrot.Plane((0, 0, 0), NORMAL3)], gravity=(0, 0, -G), dt=DT3
)
TRUE3 = jaxrot.ContactParams(k_n=K3, gamma_n=2 * 0.5 * math.sqrt(K3 * M), gamma_t=5.0, mu=0.3)


def incline_state(params, v0=2.0, omega0=0.0):
    overlap = M * G * NORMAL3[2] / K3
    x = ((R - overlap) * NORMAL3)[None]
    return INCLINE_SCENE.init(x, (v0 * DOWNHILL)[None], omega=[[0.0, omega0, 0.0]], params=params)


def incline_data(params):
    state = incline_state(params)
    _, traj = jaxrot.run(INCLINE_SCENE, state, params, N3, record_every=EVERY3)
    return state, traj


def test_mu_and_gamma_t_from_incline():
    state, traj = incline_data(TRUE3)
    stats = calibrate.slip_statistics(INCLINE_SCENE, traj, TRUE3)
    print(f"\n  incline: sliding fraction {stats['sliding_fraction']:.2f} of {stats['contact_steps']} contact-steps")
    assert 0.2 < stats["sliding_fraction"] < 0.8  # both branches are sampled: both parameters identifiable
    residuals = calibrate.trajectory_residuals(INCLINE_SCENE, state, traj, N3, EVERY3, fields=("v", "omega"))
    guess = {"mu": 0.2, "gamma_t": 7.0}
    result = calibrate.fit(calibrate.mean_squared(residuals), TRUE3, guess, loss_tol=1e-26)
    print(f"  fitted {result.params} from {guess} ({result.reason}, {result.n_iter} iterations)")
    assert_recovers(result, {"mu": 0.3, "gamma_t": 5.0}, rel=1e-6)
    # the history records every iterate
    assert result.history[0]["params"] == pytest.approx(guess)
    assert all(set(h) >= {"iteration", "loss", "params", "grad", "grad_norm"} for h in result.history)


def test_incline_with_noise_within_three_sigma():
    state, traj = incline_data(TRUE3)
    obs = {f: np.asarray(getattr(traj, f)) for f in ("v", "omega")}
    # 2% of each field's RMS as additive Gaussian noise
    rng = np.random.default_rng(3)
    sd = {f: 0.02 * np.sqrt(np.mean(a**2)) for f, a in obs.items()}
    noisy_obs = {f: a + sd[f] * rng.standard_normal(a.shape) for f, a in obs.items()}
    residuals = calibrate.trajectory_residuals(
        INCLINE_SCENE, state, noisy_obs, N3, EVERY3, fields=("v", "omega"), scale=sd
    )
    result = calibrate.fit(calibrate.mean_squared(residuals), TRUE3, {"mu": 0.2, "gamma_t": 7.0})
    # without noise= the residual scale is estimated from the fit, |r|^2 / (n - p), and should be ~1 here
    unc = calibrate.gauss_newton_uncertainty(residuals, result)
    print(f"\n  incline with 2% noise: {result.params}, std {unc['std']}, residual scale {unc['sigma']:.3f}")
    assert 0.8 < unc["sigma"] < 1.2
    for name, true in (("mu", 0.3), ("gamma_t", 5.0)):
        assert abs(result.params[name] - true) < 3 * unc["std"][name]
        assert unc["std"][name] < 0.05 * true


def test_windowed_fit_of_the_incline():
    """Multiple shooting over 10-frame windows, each started from the observed state, recovers both."""
    state, traj = incline_data(TRUE3)
    frames = jaxrot.Trajectory.concatenate([jax.tree_util.tree_map(lambda a: np.asarray(a)[None], jaxrot.Trajectory.of(state)), traj])
    residuals = calibrate.windowed_residuals(INCLINE_SCENE, frames, EVERY3, window=10, fields=("v", "omega"))
    r, aux = residuals(TRUE3)
    # a restart re-evaluates the t = 0 force with the full-step velocity (as scene.init does), where the
    # original run used the half-step one: an O(dt) mismatch of ~1e-5 m/s, not exactly 0
    assert r.shape == (10 * 10 * 2 * 3,) and float(jnp.max(jnp.abs(r))) < 1e-4 and int(aux["error"]) == 0
    result = calibrate.fit(calibrate.mean_squared(residuals), TRUE3, {"mu": 0.2, "gamma_t": 7.0})
    print(f"\n  windowed fit: {result.params} ({result.reason}, {result.n_iter} iterations)")
    assert_recovers(result, {"mu": 0.3, "gamma_t": 5.0}, rel=0.01)


# ---- case 4: mu and gamma_n from the cooling of a granular gas of 216 spheres ------------

K4 = 2e3
T_C4 = math.pi * math.sqrt(0.5 * M / K4)  # sphere-sphere
DT4 = T_C4 / 50
SIDE4 = 6  # 216 spheres
SPACING4 = (math.pi / 6 / 0.3) ** (1 / 3)  # packing fraction 0.3
N4, EVERY4 = 400, 50  # 0.4 time units, ~2 collisions per sphere: E_trans falls by half
CAPACITY4 = 16  # neighbour slots per sphere, room for the collisions to come (jaxrot.run needs no more)
TRUE4 = replace(jaxrot.params_from_restitution(0.8, T_C4, M, M), gamma_t=20.0, mu=0.3)


def gas_scene_and_state(params):
    n = SIDE4**3
    grid = np.stack(np.meshgrid(*[np.arange(SIDE4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = (grid + 0.5) * SPACING4
    rng = np.random.default_rng(4)
    v = rng.standard_normal((n, 3))
    v -= v.mean(axis=0)
    scene = jaxrot.Scene(np.full(n, R), np.full(n, M), box=SIDE4 * SPACING4, dt=DT4)
    state = scene.init(x, v, params=params)
    # the lattice start has few neighbours within reach: allocate head-room for the collisions to come
    return scene, jaxrot.simulate.grow_neighbors(scene, state, CAPACITY4 - state.neighbors.idx.shape[1])


GAS_SCENE, GAS_STATE = gas_scene_and_state(TRUE4)


def kinetic_energies(final, traj):
    """Translational and rotational kinetic energy per sphere at every frame, (2 F,)."""
    trans = 0.5 * M * jnp.mean(jnp.sum(traj.v**2, axis=-1), axis=-1)
    rot = 0.5 * 0.4 * M * R**2 * jnp.mean(jnp.sum(traj.omega**2, axis=-1), axis=-1)
    return jnp.concatenate([trans, rot])


def gas_data():
    final, traj = jaxrot.run(GAS_SCENE, GAS_STATE, TRUE4, N4, record_every=EVERY4)
    assert final.neighbors.idx.shape[1] == CAPACITY4  # the fit's rollouts cannot overflow at the truth
    return traj, np.asarray(kinetic_energies(final, traj))


def gas_residuals(observed, rel):
    """Residuals relative to the observed energies (`rel` of each; E_rot starts at 0: floor 1e-3)."""
    scale = rel * np.maximum(observed, 1e-3)
    # checkpoint="step": per-step recomputation is faster than storing 400 steps' intermediates
    return calibrate.observable_residuals(GAS_SCENE, GAS_STATE, N4, kinetic_energies, observed,
                                          record_every=EVERY4, scale=scale, checkpoint="step")


@pytest.mark.slow  # CI's budget: the incline, bounce-height and noisy-restitution fits stay in CI
def test_mu_and_gamma_n_from_a_cooling_gas_of_216_spheres():
    traj, observed = gas_data()
    f = len(observed) // 2
    stats = calibrate.slip_statistics(GAS_SCENE, traj, TRUE4)
    print(f"\n  gas: E_trans {observed[0]:.3f} -> {observed[f - 1]:.3f}, E_rot -> {observed[-1]:.3f}; "
          f"sliding fraction {stats['sliding_fraction']:.2f} of {stats['contact_steps']} contact-steps")
    assert observed[f - 1] < 0.6 * observed[0]  # the gas has cooled: collisions happened
    assert 0.2 < stats["sliding_fraction"] < 0.8  # sliding (mu) and sticking contacts both sampled
    residuals = gas_residuals(observed, 1.0)
    guess = {"mu": 0.2, "gamma_n": 0.7 * float(TRUE4.gamma_n)}
    result = calibrate.fit(calibrate.mean_squared(residuals), TRUE4, guess)
    print(f"  fitted {result.params}, true mu 0.3, gamma_n {TRUE4.gamma_n:.5f} ({result.reason}, {result.n_iter} it.)")
    assert result.converged
    assert_recovers(result, {"mu": 0.3, "gamma_n": float(TRUE4.gamma_n)}, rel=1e-6)


@pytest.mark.slow  # outside CI's budget: the noise-free gas fit above and the noisy bounce and incline fits stay in CI
def test_cooling_gas_with_noise_within_three_sigma():
    _, energies = gas_data()
    observed = noisy(energies, 0.02, seed=5)
    residuals = gas_residuals(observed, 0.02)  # in units of the noise
    guess = {"mu": 0.2, "gamma_n": 0.7 * float(TRUE4.gamma_n)}
    result = calibrate.fit(calibrate.mean_squared(residuals), TRUE4, guess)
    unc = calibrate.gauss_newton_uncertainty(residuals, result, noise=1.0)
    print(f"\n  gas with 2% noise on {len(observed)} energies: {result.params}, std {unc['std']} "
          f"({result.reason}, {result.n_iter} it.)")
    assert result.reason in ("loss_tol", "rtol", "gtol", "stalled")
    for name, true in (("mu", 0.3), ("gamma_n", float(TRUE4.gamma_n))):
        assert 0 < unc["std"][name] < 0.1 * true
        assert abs(result.params[name] - true) < 3 * unc["std"][name]


def test_history_records_the_loss_and_gradient_of_its_parameters():
    """fit reuses the loss and gradient the line search computed at the accepted point: they
    must be those of the recorded parameters (a closed-form loss, minimum at mu = 0.3, gamma_t = 5)."""
    loss = lambda p: jnp.log(p.mu / 0.3) ** 2 + 0.1 * (p.gamma_t - 5.0) ** 2 + 0.05 * jnp.log(p.mu / 0.3) * (p.gamma_t - 5.0)
    result = calibrate.fit(loss, TRUE3, {"mu": 0.1, "gamma_t": 9.0})
    assert result.converged and result.n_iter >= 3
    assert_recovers(result, {"mu": 0.3, "gamma_t": 5.0}, rel=1e-4)
    for h in result.history:
        p = replace(TRUE3, **h["params"])
        assert h["loss"] == pytest.approx(float(loss(p)), rel=1e-9, abs=1e-14)
        g = jax.grad(loss)(p)
        assert h["grad"]["gamma_t"] == pytest.approx(float(g.gamma_t), rel=1e-6, abs=1e-9)


# ---- bad input ------------------------------------------------------------------------


def _incline_loss():
    state, traj = incline_data(TRUE3)
    return state, traj, calibrate.mean_squared(
        calibrate.trajectory_residuals(INCLINE_SCENE, state, traj, N3, EVERY3, fields=("v", "omega"))
    )


def test_guess_outside_the_physical_range_is_refused():
    loss = lambda p: (p.mu - 0.3) ** 2
    with pytest.raises(ValueError, match=r"guess\['mu'\] = -0.1 is outside its physical range \(mu > 0\)"):
        calibrate.fit(loss, TRUE3, {"mu": -0.1})
    to_params = calibrate.restitution_params(T_C1, M)
    with pytest.raises(ValueError, match=r"guess\['restitution'\] = 1.2 is outside .*in \(0, 1\)"):
        calibrate.fit(loss, TRUE1, {"restitution": 1.2}, to_params=to_params)
    with pytest.raises(ValueError, match=r"guess has 'restitution', not a field of ContactParams"):
        calibrate.fit(loss, TRUE1, {"restitution": 0.5})
    with pytest.raises(ValueError, match=r"base.gamma_t = -1.0 must be finite and >= 0"):
        calibrate.fit(loss, replace(TRUE3, gamma_t=-1.0), {"mu": 0.2})


def test_observations_of_the_wrong_shape_or_with_nan_are_refused():
    state, traj = incline_data(TRUE3)
    v = np.asarray(traj.v)
    with pytest.raises(ValueError, match=r"observed\['v'\] has shape \(99, 1, 3\); expected \(100, 1, 3\)"):
        calibrate.trajectory_residuals(INCLINE_SCENE, state, {"v": v[1:]}, N3, EVERY3, fields="v")
    bad = v.copy()
    bad[7, 0, 1] = np.nan
    with pytest.raises(ValueError, match=r"observed\['v'\] contains 1 non-finite value\(s\).*index \(7, 0, 1\)"):
        calibrate.trajectory_residuals(INCLINE_SCENE, state, {"v": bad}, N3, EVERY3, fields="v")
    with pytest.raises(ValueError, match=r"observed has no 'omega'"):
        calibrate.trajectory_residuals(INCLINE_SCENE, state, {"v": v}, N3, EVERY3, fields=("v", "omega"))
    with pytest.raises(ValueError, match=r"target has shape \(3,\) but observable returns shape \(1, 3\)"):
        calibrate.observable_residuals(INCLINE_SCENE, state, 10, lambda s: s.v, np.zeros(3))
    with pytest.raises(ValueError, match=r"target contains 1 non-finite"):
        calibrate.observable_residuals(INCLINE_SCENE, state, 10, lambda s: s.v, np.array([[0.0, np.nan, 0.0]]))


def test_a_loss_that_does_not_depend_on_mu_is_refused():
    # a sphere set down at rest on a gentle incline with ample friction only ever sticks (rolls)
    params = replace(TRUE3, mu=0.8)
    state = incline_state(params, v0=0.0)
    n = 200
    _, traj = jaxrot.run(INCLINE_SCENE, state, params, n, record_every=10)
    stats = calibrate.slip_statistics(INCLINE_SCENE, traj, params)
    assert stats["sliding"] == 0 and stats["contact_steps"] == 20
    residuals = calibrate.trajectory_residuals(INCLINE_SCENE, state, traj, n, 10, fields="v")
    loss = calibrate.mean_squared(residuals)
    with pytest.raises(ValueError, match=r"does not depend on mu .*gradient is exactly 0.*slip_statistics"):
        calibrate.fit(loss, params, {"mu": 0.5, "gamma_t": 4.0})
    with pytest.warns(RuntimeWarning, match=r"does not depend on mu"):
        calibrate.fit(loss, params, {"mu": 0.5}, zero_gradient="warn", max_iter=0)


def test_non_finite_loss_or_gradient_raises_with_iteration_and_parameters():
    with pytest.raises(calibrate.CalibrationError, match=r"the loss is nan at iteration 0 with parameters \{'mu': 0.5\}"):
        calibrate.fit(lambda p: jnp.log(p.mu - 1.0), TRUE3, {"mu": 0.5})
    with pytest.raises(calibrate.CalibrationError, match=r"gradient with respect to mu is not finite .* at iteration 0"):
        calibrate.fit(lambda p: jnp.sqrt(p.mu - 0.5), TRUE3, {"mu": 0.5})
    # a loss that goes non-finite after a few steps: the iteration number says when
    with pytest.raises(calibrate.CalibrationError, match=r"the loss is (nan|inf) at iteration [1-9]") as info:
        calibrate.fit(lambda p: (p.mu - 2.0) ** 2 + jnp.where(p.mu > 1.0, jnp.nan, 0.0), TRUE3, {"mu": 0.5},
                      optimizer=__import__("optax").sgd(1.0))
    assert info.value.iteration >= 1 and len(info.value.history) == info.value.iteration


def test_a_simulation_error_flag_during_a_fit_raises():
    # a neighbour list made small on purpose (measured at the start, where the spheres are out of
    # each other's reach): the collision overflows it, a fatal flag in every rollout of the fit
    scene = jaxrot.Scene([R, R], [M, M], dt=DT1, capacity_multiplier=1.0)
    state = scene.init([[0.0, 0, 0], [2 * R + 0.6, 0.01, 0]], v=[[1.0, 0, 0], [-1.0, 0, 0]], params=TRUE1)
    assert state.neighbors.idx.shape[1] == 0
    residuals = calibrate.observable_residuals(scene, state, 600, lambda s: s.v[:, 0], np.array([-0.8, 0.8]))
    with pytest.raises(calibrate.CalibrationError, match=r"iteration 0 .*raised error flags: .*neighbour list overflowed"):
        calibrate.fit(calibrate.mean_squared(residuals), TRUE1, {"gamma_n": 3.0})

