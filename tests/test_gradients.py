"""Gradients of rollouts: jax.grad against central finite differences, no NaN at the law's corners, transforms.

Every loss is a linear functional of the final state (weights on v, omega, q and
the kinetic energy) of a fixed-length `jaxrot.rollout`, differentiated with
respect to the contact parameters and the initial v and omega. One compiled
value-and-gradient function serves each (scene, n_steps), so the tests of one
regime share it.

Finite differences are central, with a step h relative to the parameter, and
are only trusted where they are converged (h and h/10 agree) and the scene stays
away from the switches of the law: no step sits within a small fraction of a
step of a contact beginning or ending, of the normal force changing sign, of
the clamp engaging, or of the friction changing between its viscous and Coulomb
branches. The tests check those margins from the recorded trajectory with an
independent numpy evaluation of the law, and check that each regime really is
the regime it claims (sliding, sticking, clamped).
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import ContactParams

R, M = 0.5, 1.0
THETA_NAMES = ("k_n", "gamma_n", "gamma_t", "mu")
FD_REL_STEP = 1e-5
RTOL = 1e-6


# ---- the generic differentiable loss ------------------------------------------------


def _observe(scene, s, w):
    """sum w.v + w.omega + w.q + w_ke (translational + rotational kinetic energy)."""
    mass = jnp.asarray(scene.mass, s.x.dtype)
    inertia = jnp.asarray(scene.inertia, s.x.dtype)
    kinetic = 0.5 * jnp.sum(mass * jnp.sum(s.v**2, axis=1)) + 0.5 * jnp.sum(inertia * jnp.sum(s.omega**2, axis=1))
    return jnp.sum(w["v"] * s.v) + jnp.sum(w["omega"] * s.omega) + jnp.sum(w["q"] * s.q) + w["ke"] * kinetic


def _params(theta):
    return ContactParams(k_n=theta[0], gamma_n=theta[1], gamma_t=theta[2], mu=theta[3])


@functools.lru_cache(maxsize=None)
def value_and_grads(scene, n_steps):
    """jit(value_and_grad) of the loss over (theta, v0, omega0); aux: final state and every-step trajectory."""

    def loss(theta, v0, omega0, state, w):
        s, traj = jaxrot.rollout(scene, state.replace(v=v0, omega=omega0), _params(theta), n_steps, record_every=1)
        return _observe(scene, s, w), (s, traj)

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))


def weights(scene, v=None, omega=None, q=None, ke=0.0):
    n = scene.n
    full = lambda a, width: jnp.zeros((n, width)) if a is None else jnp.asarray(a, float).reshape(n, width)
    return {"v": full(v, 3), "omega": full(omega, 3), "q": full(q, 4), "ke": jnp.asarray(ke, float)}


class Case:
    """A scene, an initial state, parameters theta = (k_n, gamma_n, gamma_t, mu), a step count and a loss."""

    def __init__(self, scene, state, theta, n_steps, w):
        self.scene, self.state, self.n_steps, self.w = scene, state, n_steps, w
        self.theta = np.asarray(theta, float)
        self.v0 = np.asarray(state.v)
        self.omega0 = np.asarray(state.omega)
        self._f = value_and_grads(scene, n_steps)
        (self.value, (self.final, self.traj)), grads = self(self.theta, self.v0, self.omega0)
        self.grad = dict(zip(THETA_NAMES, np.asarray(grads[0])))
        self.grad_v = np.asarray(grads[1])
        self.grad_omega = np.asarray(grads[2])
        self.params = _params(self.theta)

    def __call__(self, theta, v0, omega0):
        return self._f(jnp.asarray(theta), jnp.asarray(v0), jnp.asarray(omega0), self.state, self.w)

    def loss(self, theta=None, v0=None, omega0=None):
        pick = lambda a, b: b if a is None else a
        (value, _), _ = self(pick(theta, self.theta), pick(v0, self.v0), pick(omega0, self.omega0))
        return float(value)

    def perturbed(self, which, index, h):
        args = {"theta": self.theta.copy(), "v0": self.v0.copy(), "omega0": self.omega0.copy()}
        args[which][index] += h
        return self.loss(**args)

    def all_grads_finite(self):
        leaves = [np.asarray(list(self.grad.values())), self.grad_v, self.grad_omega]
        return all(np.all(np.isfinite(g)) for g in leaves) and np.isfinite(self.value)


def central_difference(case, which, index, h):
    return (case.perturbed(which, index, h) - case.perturbed(which, index, -h)) / (2 * h)


def assert_matches_fd(case, which, index, rtol=RTOL, rel_step=FD_REL_STEP, abs_step=None):
    """jax.grad against a converged central difference; returns the relative error."""
    if which == "theta":
        ad = case.grad[THETA_NAMES[index]]
        x = case.theta[index]
    else:
        ad = (case.grad_v if which == "v0" else case.grad_omega)[index]
        x = (case.v0 if which == "v0" else case.omega0)[index]
    h = abs_step if abs_step is not None else rel_step * abs(x)
    assert h > 0
    fd = central_difference(case, which, index, h)
    fd_fine = central_difference(case, which, index, h / 10)
    assert abs(fd) > 0 and np.isfinite(ad)
    converged = abs(fd - fd_fine) / abs(fd)
    assert converged < rtol, f"finite difference not converged for {which}[{index}]: {fd} vs {fd_fine}"
    error = abs(ad - fd) / abs(fd)
    assert error < rtol, f"d/d {which}[{index}]: jax.grad {ad!r}, finite difference {fd!r} (rel. error {error:.2e})"
    print(f"  d/d {which}[{index}]: grad {ad:.12g}, fd {fd:.12g}, rel. error {error:.1e}, fd h vs h/10 {converged:.1e}")
    return error


# ---- an independent evaluation of the law on a recorded trajectory -------------------


def law_inputs(scene, traj, params):
    """What the law saw at every recorded step, evaluated in numpy for all sphere pairs and walls.

    The forces of frame t were computed at x(t) with the half-step velocities
    v(t) - dt/2 F(t)/m (and likewise omega), which are reconstructed here.
    Returns a dict of arrays over (frame, contact): overlap, v_n (normal
    velocity, negative approaching), f_n (the unclamped normal force k delta -
    gamma v_n) and slip |v_s|, for the candidate contacts (pairs i < j, then
    sphere-wall), and the approach speed scale |v_n| + |v_s| + 1e-300.
    """
    dt = scene.dt
    x = np.asarray(traj.x, float)
    mass, inertia, radius = scene.mass, scene.inertia, scene.radius
    v = np.asarray(traj.v) - 0.5 * dt * np.asarray(traj.force) / mass[None, :, None]
    w = np.asarray(traj.omega) - 0.5 * dt * np.asarray(traj.torque) / inertia[None, :, None]
    blocks = []
    i, j = np.triu_indices(scene.n, 1)
    if i.size:
        d = x[:, i] - x[:, j]
        if scene.box is not None:
            d -= scene.box * np.round(d / scene.box)
        r = np.linalg.norm(d, axis=-1)
        normal = d / np.where(r > 0, r, 1.0)[..., None]
        spin = radius[i, None] * w[:, i] + radius[j, None] * w[:, j]
        blocks.append((radius[i] + radius[j] - r, normal, v[:, i] - v[:, j], spin))
    for wall in scene.walls:
        normal = np.broadcast_to(wall.normal, x.shape)
        blocks.append((radius - (x - wall.point) @ wall.normal, normal, v, radius[None, :, None] * w))
    overlap, normal, v_ij, spin = (np.concatenate(parts, axis=1) for parts in zip(*blocks))
    v_n = np.sum(normal * v_ij, axis=-1)
    v_s = v_ij - normal * v_n[..., None] + np.cross(normal, spin)
    k_n, gamma_n = float(params.k_n), float(params.gamma_n)
    return {
        "overlap": overlap,
        "v_n": v_n,
        "f_n": k_n * overlap - gamma_n * v_n,
        "slip": np.linalg.norm(v_s, axis=-1),
        "speed": np.abs(v_n) + np.linalg.norm(v_s, axis=-1) + 1e-300,
    }


def switch_margins(scene, case):
    """Distances, in units of one step's change, of the trajectory from every switch of the law.

    onset: |overlap| / (speed dt) over all candidates, how far each step is from
    a contact beginning or ending; normal: |f_n| / (k_n speed dt) in contact,
    from the normal force changing sign (the clamp, and |F_n| in the cap);
    friction: |gamma_t slip - mu |f_n|| / (gamma_t slip + mu |f_n|) in contact,
    from the viscous/Coulomb switch. A perturbation of relative size h moves
    these by about h times the number of steps, so margins well above that keep
    finite differences on one smooth branch.
    """
    li = law_inputs(scene, case.traj, case.params)
    k_n, gamma_t, mu = (float(getattr(case.params, a)) for a in ("k_n", "gamma_t", "mu"))
    dt = scene.dt
    onset = np.min(np.abs(li["overlap"]) / (li["speed"] * dt))
    touching = li["overlap"] > 0
    out = {"onset": onset, "contact_frames": int(touching.sum())}
    if touching.any():
        f_abs = np.abs(li["f_n"][touching])
        out["normal"] = np.min(f_abs / (k_n * li["speed"][touching] * dt))
        viscous, cap = gamma_t * li["slip"][touching], mu * f_abs
        if scene.law.friction and (gamma_t > 0 or mu > 0):
            out["friction"] = np.min(np.abs(viscous - cap) / (viscous + cap + 1e-300))
    return out


def assert_away_from_switches(scene, case, onset=1e-2, normal=1e-2, friction=1e-3):
    m = switch_margins(scene, case)
    assert m["onset"] > onset, m
    if "normal" in m:
        assert m["normal"] > normal, m
    if "friction" in m:
        assert m["friction"] > friction, m
    return m


# ---- scenes --------------------------------------------------------------------------

# Two unit spheres head on (pair contact duration T_PAIR), as in test_impact.py.
K_PAIR = 1e4
GAMMA_PAIR = 2 * 0.5 * 0.3 * math.sqrt(K_PAIR / 0.5)  # damping ratio 0.3
T_PAIR = math.pi / math.sqrt(K_PAIR / 0.5 - (GAMMA_PAIR / 2 / 0.5) ** 2)
DT_PAIR = T_PAIR / 50
PAIR_STEPS = 150
# The switch checks below rebuild the law's inputs from the half-step velocities, so these
# scenes use that damping velocity explicitly (and the lecture's orientation update).
HALF_STEP = dict(damping_velocity="half_step", orientation="lecture")
PAIR = jaxrot.Scene(np.full(2, R), np.full(2, M), dt=DT_PAIR, **HALF_STEP)

# One sphere on a floor under gravity (sphere-wall contact duration T_WALL), as in test_friction.py.
G, K_WALL = 9.81, 1e5
T_WALL = math.pi * math.sqrt(M / K_WALL)
DT_WALL = T_WALL / 50
FLOOR_STEPS = 200
FLOOR = jaxrot.Scene([R], [M], walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], gravity=(0, 0, -G), dt=DT_WALL, **HALF_STEP)
GAMMA_WALL = 2 * 0.5 * math.sqrt(K_WALL * M)  # damping ratio 0.5


def head_on_state(scene, gap_steps=25.37, v0=1.0, omega=None):
    """Spheres approaching at relative speed v0, touching after gap_steps steps (off the step grid)."""
    gap = v0 * gap_steps * scene.dt
    x = np.array([[0.0, 0, 0], [2 * R + gap, 0, 0]])
    v = np.array([[v0 / 2, 0, 0], [-v0 / 2, 0, 0]])
    return scene.init(x, v, omega=omega, params=ContactParams(k_n=K_PAIR, gamma_n=GAMMA_PAIR))


def resting_on_floor(v=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0)):
    """The sphere at its equilibrium overlap m g / k on the floor."""
    x = [[0.0, 0.0, R - M * G / K_WALL]]
    return FLOOR.init(x, [list(v)], omega=[list(omega)], params=ContactParams(k_n=K_WALL))


def relative_velocity_weights(scene):
    return weights(scene, v=[[-1, 0, 0], [1, 0, 0]])


# ---- 1. normal impact ------------------------------------------------------------------


def test_head_on_impact_gradients_match_finite_differences():
    case = Case(PAIR, head_on_state(PAIR), (K_PAIR, GAMMA_PAIR, 0.0, 0.0), PAIR_STEPS, relative_velocity_weights(PAIR))
    assert int(case.final.error) == 0
    overlap = 2 * R - np.asarray(case.traj.x[:, 1, 0] - case.traj.x[:, 0, 0])
    assert overlap.max() > 0 and overlap[-1] < 0  # the contact happened and is over
    assert 0.3 < case.value < 0.9  # a rebound with restitution ~ 0.39
    assert_away_from_switches(PAIR, case)
    errors = [assert_matches_fd(case, "theta", THETA_NAMES.index(p)) for p in ("gamma_n", "k_n")]
    assert case.grad["gamma_n"] < 0  # more damping, less rebound
    # no slip in a head-on impact (to roundoff: x_hat = d * (1/|d|) is not exactly +-1 along x)
    assert abs(case.grad["gamma_t"]) < 1e-15 and abs(case.grad["mu"]) < 1e-15
    print("worst", max(errors))


# ---- 2. sliding on a floor (Coulomb cap) ---------------------------------------------


def floor_case(v0, omega0=(0.0, 0.0, 0.0), gamma_t=50.0, mu=0.5, w=None, gamma_n=GAMMA_WALL):
    state = resting_on_floor(v0, omega0)
    w = weights(FLOOR, v=[[1, 0, 0]]) if w is None else w
    return Case(FLOOR, state, (K_WALL, gamma_n, gamma_t, mu), FLOOR_STEPS, w)


def floor_friction(case):
    """Per frame: gamma_t |v_s| (law's half-step velocities), mu |F_n| and |F_t| from the state's force."""
    li = law_inputs(FLOOR, case.traj, case.params)
    force = np.asarray(case.traj.force)[:, 0]
    f_n = force[:, 2] + M * G  # the contact's normal force (the state's force includes gravity)
    f_t = np.linalg.norm(force[:, :2], axis=1)
    gamma_t, mu = float(case.params.gamma_t), float(case.params.mu)
    return gamma_t * li["slip"][:, 0], mu * np.abs(f_n), f_t, li


def test_sliding_sphere_velocity_gradient_wrt_mu():
    case = floor_case(v0=(1.0, 0.0, 0.0))
    assert int(case.final.error) == 0
    viscous, cap, f_t, li = floor_friction(case)
    assert np.all(li["overlap"][:, 0] > 0)  # in contact throughout
    assert np.all(viscous > 1.5 * cap)  # sliding at every step: gamma_t |v_s| > mu |F_n|
    np.testing.assert_allclose(f_t, cap, rtol=1e-10)  # the friction sits at the Coulomb cap
    assert_away_from_switches(FLOOR, case)
    error = assert_matches_fd(case, "theta", THETA_NAMES.index("mu"))
    # F_n = m g throughout (the sphere rests at its equilibrium overlap): v_x = v0 - mu g t, less the
    # first half kick, whose force scene.init evaluated without friction
    assert case.grad["mu"] == pytest.approx(-G * (FLOOR_STEPS - 0.5) * DT_WALL, rel=1e-6)
    assert case.grad["gamma_t"] == 0.0  # the cap does not depend on gamma_t
    print("worst", error)


# ---- 3. sticking (viscous friction) --------------------------------------------------


def test_sticking_sphere_gradient_wrt_gamma_t_and_zero_wrt_mu():
    v0, gamma_t = 0.5, 5.0
    case = floor_case(v0=(v0, 0.0, 0.0), gamma_t=gamma_t)
    assert int(case.final.error) == 0
    viscous, cap, f_t, li = floor_friction(case)
    assert np.all(li["overlap"][:, 0] > 0)
    assert np.all(viscous < 0.9 * cap)  # viscous at every step: gamma_t |v_s| < mu |F_n|
    assert li["slip"][-1, 0] > 0.1 * v0  # still slipping at the end: gamma_t matters
    assert_away_from_switches(FLOOR, case)
    error = assert_matches_fd(case, "theta", THETA_NAMES.index("gamma_t"))
    assert case.grad["mu"] == 0.0  # exactly: the sticking branch does not read mu
    # closed form: the slip decays as exp(-7 gamma_t t / 2m), v_x = v0 (5 + 2 exp(-7 gamma_t t / 2m)) / 7
    t = FLOOR_STEPS * DT_WALL
    assert case.grad["gamma_t"] == pytest.approx(-v0 * t / M * math.exp(-3.5 * gamma_t * t / M), rel=2e-2)
    print("worst", error)


# ---- 4. oblique impact on a wall -----------------------------------------------------


def test_oblique_wall_impact_rebound_spin_gradients():
    vx, vz, gamma_n, gamma_t, mu = 2.0, 1.0, 100.0, 30.0, 0.2
    x = [[0.0, 0.0, R + vz * 20.6 * DT_WALL]]  # touches after about 20.6 steps (gravity shortens it a little)
    state = FLOOR.init(x, [[vx, 0.0, -vz]], params=ContactParams(k_n=K_WALL))
    case = Case(FLOOR, state, (K_WALL, gamma_n, gamma_t, mu), FLOOR_STEPS, weights(FLOOR, omega=[[0, 1, 0]]))
    assert int(case.final.error) == 0
    viscous, cap, _, li = floor_friction(case)
    touching = li["overlap"][:, 0] > 0
    assert touching.any() and not touching[-50:].any()  # the impact is over well before the end
    sliding = touching & (viscous > cap)
    sticking = touching & (viscous < cap)
    assert sliding.sum() >= 5 and sticking.sum() >= 5  # both branches act, so both parameters matter
    assert case.value > 1.0  # the rebound spin omega_y (spun up by friction, positive for +x motion)
    margins = assert_away_from_switches(FLOOR, case)
    errors = [assert_matches_fd(case, "theta", THETA_NAMES.index(p)) for p in ("mu", "gamma_t")]
    print("margins", margins, "worst", max(errors))


# ---- 5. many spheres in a periodic box ------------------------------------------------

LATTICE = 1.05
BOX = jaxrot.Scene(np.full(27, R), np.full(27, M), box=3 * LATTICE, dt=DT_PAIR, capacity_multiplier=2.0, **HALF_STEP)
BOX_STEPS = 200


def box_state(seed=3, speed=0.3, jitter=0.01):
    rng = np.random.default_rng(seed)
    g = (np.arange(3) + 0.5) * LATTICE
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + rng.uniform(-jitter, jitter, (27, 3))
    v = rng.normal(0.0, speed, (27, 3))
    v -= v.mean(axis=0)
    return BOX.init(x, v, params=ContactParams(k_n=K_PAIR))


def test_many_spheres_kinetic_energy_gradients():
    case = Case(BOX, box_state(), (K_PAIR, GAMMA_PAIR, 5.0, 0.3), BOX_STEPS, weights(BOX, ke=1.0))
    assert int(case.final.error) == 0
    li = law_inputs(BOX, case.traj, case.params)
    touching = li["overlap"] > 0
    n_contacts = int(touching.any(axis=0).sum())
    assert 8 <= n_contacts <= 16, n_contacts
    viscous, cap = 5.0 * li["slip"][touching], 0.3 * np.abs(li["f_n"][touching])
    assert (viscous > cap).sum() >= 10 and (viscous < cap).sum() >= 10  # sliding and sticking contacts
    margins = assert_away_from_switches(BOX, case)
    # d/d mu is small against the energy (2.5): a larger step keeps roundoff out of the difference
    errors = [
        assert_matches_fd(case, "theta", THETA_NAMES.index("gamma_n")),
        assert_matches_fd(case, "theta", THETA_NAMES.index("mu"), rel_step=1e-3),
    ]
    # one velocity component of a sphere that collides: the one with the largest gradient
    i, c = np.unravel_index(np.argmax(np.abs(case.grad_v)), case.grad_v.shape)
    errors.append(assert_matches_fd(case, "v0", (i, c)))
    print("contacts", n_contacts, "margins", margins, "worst", max(errors))


# ---- no NaN or inf in gradients ----------------------------------------------------------

# A scene with the clamp and the exponential orientation update (the two options that have corners).
CLAMPED = jaxrot.Scene(np.full(2, R), np.full(2, M), dt=DT_PAIR, clamp_normal=True, **{**HALF_STEP, "orientation": "exponential"})


def test_rolling_without_slip_has_finite_gradients():
    # v = R omega: the contact point is at rest, v_s = 0 exactly at every step
    case = floor_case(v0=(1.0, 0.0, 0.0), omega0=(0.0, 1.0 / R, 0.0), w=weights(FLOOR, v=[[1, 0, 0]], omega=[[0, 1, 0]]))
    assert int(case.final.error) == 0
    assert np.all(np.asarray(case.traj.force)[:, 0, :2] == 0.0)  # no friction acts...
    assert np.all(np.asarray(case.traj.torque) == 0.0)
    assert np.all(np.asarray(case.traj.v)[:, 0, 0] == 1.0)  # ...the sphere rolls on unchanged
    assert case.all_grads_finite()
    assert case.grad["gamma_t"] == 0.0 and case.grad["mu"] == 0.0
    # a perturbed slip decays viscously: the gradient is finite and right
    errors = [assert_matches_fd(case, "v0", (0, 0)), assert_matches_fd(case, "omega0", (0, 1))]
    print("worst", max(errors))


# Without friction in the clamped scene: with it, its clamped (F_n = 0) steps at zero slip would hit the
# bug that test_zero_slip_with_zero_coulomb_cap_has_the_right_gradient shows.
@pytest.mark.parametrize(
    "scene, friction",
    [(PAIR, (5.0, 0.3)), (CLAMPED, (0.0, 0.0))],
    ids=["lecture-orientation", "exponential-orientation"],
)
def test_no_spin_has_finite_gradients(scene, friction):
    # head on, no slip: omega stays exactly 0; the loss reads q, so d/d omega0 goes through the q update
    w = weights(scene, v=[[-1, 0, 0], [1, 0, 0]], q=[[0, 1, 1, 1], [0, 1, -1, 1]])
    case = Case(scene, head_on_state(scene), (K_PAIR, GAMMA_PAIR) + friction, PAIR_STEPS, w)
    assert int(case.final.error) == 0
    assert np.all(np.asarray(case.traj.omega) == 0.0)
    assert np.all(np.asarray(case.traj.q) == np.array([1.0, 0, 0, 0]))
    assert case.all_grads_finite()
    assert np.all(case.grad_omega != 0)  # the orientation responds to spin
    errors = [assert_matches_fd(case, "omega0", (0, c), abs_step=1e-4) for c in range(3)]
    errors.append(assert_matches_fd(case, "theta", THETA_NAMES.index("gamma_n")))
    print("worst", max(errors))


def test_coincident_centres_have_finite_gradients():
    x = np.zeros((2, 3))
    v = np.array([[0.1, 0.2, 0.0], [0.0, -0.1, 0.3]])
    params = ContactParams(k_n=K_PAIR, gamma_n=GAMMA_PAIR, gamma_t=5.0, mu=0.3)
    state = PAIR.init(x, v, omega=[[0, 0, 1.0], [1.0, 0, 0]], params=params)
    f0 = np.asarray(state.force)
    assert np.all(np.isfinite(f0)) and np.all(np.isfinite(np.asarray(state.torque)))
    # the rollout flags the overlap and freezes; its gradient must still be finite
    case = Case(PAIR, state, (K_PAIR, GAMMA_PAIR, 5.0, 0.3), PAIR_STEPS, weights(PAIR, v=np.ones((2, 3)), ke=1.0))
    assert int(case.final.error) & jaxrot.errors.EXCESSIVE_OVERLAP
    assert case.all_grads_finite()
    # one unguarded step, differentiated with respect to everything
    step = make_step_loss(PAIR)
    value, grads = step(jnp.asarray([K_PAIR, GAMMA_PAIR, 5.0, 0.3]), state.x, state.v, state.omega, state)
    assert np.isfinite(value)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g))), grads


@functools.lru_cache(maxsize=None)
def make_step_loss(scene):
    """value_and_grad of one unguarded step over (theta, x, v, omega)."""

    def loss(theta, x, v, omega, state):
        s = jaxrot.make_step(scene)(state.replace(x=x, v=v, omega=omega), _params(theta))
        return jnp.sum(s.v) + jnp.sum(s.omega) + jnp.sum(s.x) + jnp.sum(s.force) + jnp.sum(s.torque)

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3)))


@pytest.mark.parametrize("kind", ["pair-begins", "pair-ends", "wall-begins"])
def test_contact_beginning_or_ending_exactly_at_a_step_has_finite_gradients(kind):
    theta = (K_PAIR, GAMMA_PAIR, 5.0, 0.3)
    if kind == "wall-begins":
        # exactly touching the floor (overlap 0.0) at t = 0, falling obliquely
        state = FLOOR.init([[0.0, 0.0, R]], [[0.5, 0.0, -0.5]], params=ContactParams(k_n=K_WALL))
        case = Case(FLOOR, state, (K_WALL, GAMMA_WALL, 5.0, 0.3), FLOOR_STEPS, weights(FLOOR, v=[[1, 1, 1]], ke=1.0))
        overlap = R - np.asarray(case.traj.x[:, 0, 2])
    else:
        sign = 1.0 if kind == "pair-begins" else -1.0
        x = np.array([[0.0, 0, 0], [2 * R, 0, 0]])  # exactly touching: overlap 0.0
        v = sign * np.array([[0.5, 0.1, 0], [-0.5, 0, 0.1]])
        state = PAIR.init(x, v, params=ContactParams(k_n=K_PAIR))
        case = Case(PAIR, state, theta, PAIR_STEPS, weights(PAIR, v=np.ones((2, 3)), ke=1.0))
        overlap = 2 * R - np.linalg.norm(np.asarray(case.traj.x[:, 1] - case.traj.x[:, 0]), axis=1)
    assert int(case.final.error) == 0
    assert overlap[0] > 0 if kind != "pair-ends" else np.all(overlap < 0)  # begins at step 1 / has just ended
    assert case.all_grads_finite()
    assert all(g != 0 for g in case.grad.values()) or kind == "pair-ends"


def test_clamp_switching_on_has_finite_and_correct_gradients():
    case = Case(CLAMPED, head_on_state(CLAMPED), (K_PAIR, GAMMA_PAIR, 0.0, 0.0), PAIR_STEPS, relative_velocity_weights(CLAMPED))
    assert int(case.final.error) == 0
    li = law_inputs(CLAMPED, case.traj, case.params)
    clamped = (li["overlap"][:, 0] > 0) & (li["f_n"][:, 0] < 0)
    assert clamped.sum() >= 3  # the clamp engages at the end of the contact...
    assert np.all(np.asarray(case.traj.force)[clamped] == 0.0)  # ...and zeroes the force there
    assert case.all_grads_finite()
    assert_away_from_switches(CLAMPED, case)
    errors = [assert_matches_fd(case, "theta", THETA_NAMES.index(p)) for p in ("gamma_n", "k_n")]
    print("worst", max(errors))


# ---- transforms -----------------------------------------------------------------------


def _float_leaves(state):
    return [np.asarray(getattr(state, f)) for f in ("x", "v", "q", "omega", "force", "torque")]


def test_jit_equals_eager_and_the_step_compiles_once():
    # in contact, obliquely, with spin: every term of the law is active
    x = np.array([[0.0, 0, 0], [0.98, 0.1, 0]])
    v = np.array([[0.5, 0.2, 0], [-0.5, 0, 0.1]])
    omega = np.array([[0, 0, 3.0], [1.0, 0, 0]])
    params = ContactParams(k_n=K_PAIR, gamma_n=GAMMA_PAIR, gamma_t=5.0, mu=0.3)
    state = PAIR.init(x, v, omega=omega, params=params)
    step = jaxrot.make_step(PAIR)
    assert jaxrot.make_step(PAIR) is step
    jitted = step(state, params)
    with jax.disable_jit():
        eager = step(state, params)
    assert np.any(np.asarray(jitted.torque) != 0)
    for a, b in zip(_float_leaves(jitted), _float_leaves(eager)):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    assert int(jitted.step) == int(eager.step) == 1 and int(jitted.error) == int(eager.error) == 0
    s = state
    for _ in range(5):
        s = step(s, ContactParams(k_n=K_PAIR, gamma_n=GAMMA_PAIR, gamma_t=5.0, mu=0.3))
    assert int(s.step) == 5
    assert step._cache_size() == 1


def test_vmap_of_rollout_over_gamma_n_equals_a_loop():
    state = head_on_state(PAIR)
    gammas = jnp.asarray([0.5, 1.0, 2.0]) * GAMMA_PAIR
    batched = jax.jit(
        jax.vmap(lambda g: jaxrot.rollout(PAIR, state, ContactParams(k_n=K_PAIR, gamma_n=g), PAIR_STEPS))
    )(gammas)
    f = value_and_grads(PAIR, PAIR_STEPS)
    w = relative_velocity_weights(PAIR)
    for b, g in enumerate(gammas):
        theta = jnp.asarray([K_PAIR, g, 0.0, 0.0])
        (_, (single, _)), _ = f(theta, state.v, state.omega, state, w)
        for a, c in zip(_float_leaves(single), _float_leaves(batched)):
            np.testing.assert_allclose(a, np.asarray(c)[b], rtol=1e-12, atol=1e-12)
    v_rel = np.asarray(batched.v[:, 1, 0] - batched.v[:, 0, 0])
    assert v_rel[0] > v_rel[1] > v_rel[2] > 0  # more damping, less rebound: the three runs differ


# ---- zero slip against a zero Coulomb cap ------------------------------------------


@pytest.mark.parametrize("kind", ["mu-zero", "clamped-step"])
def test_zero_slip_with_zero_coulomb_cap_has_the_right_gradient(kind):
    if kind == "mu-zero":
        # frictionless (mu = 0) head-on impact: gamma_t cannot matter, yet the gradient of the final
        # transverse velocity with respect to the initial one depends on it
        scene, theta, index = PAIR, (K_PAIR, GAMMA_PAIR, 5.0, 0.0), (0, 1)
        w, which, step = weights(PAIR, v=[[0, 1, 0], [0, 0, 0]]), "v0", dict(abs_step=1e-6)
    else:
        # clamped impact with friction, no slip: a spin about z would slip, but not on the clamped steps
        scene, theta, index = CLAMPED, (K_PAIR, GAMMA_PAIR, 5.0, 0.3), (0, 2)
        w, which, step = weights(CLAMPED, q=[[0, 1, 1, 1], [0, 1, -1, 1]]), "omega0", dict(abs_step=1e-4)
    case = Case(scene, head_on_state(scene), theta, PAIR_STEPS, w)
    assert int(case.final.error) == 0
    assert case.all_grads_finite()
    assert_matches_fd(case, which, index, **step)


def test_states_of_one_scene_share_the_compiled_step():
    step = jaxrot.make_step(PAIR)
    params = ContactParams(k_n=K_PAIR, gamma_n=GAMMA_PAIR)
    before = step._cache_size()
    for gap in (3.3, 4.7):
        step(head_on_state(PAIR, gap_steps=gap), params)
    assert step._cache_size() - before <= 1
