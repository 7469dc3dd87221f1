"""A contact law defined in this file and plugged in with one registry line.

The package asks the law for everything specific to it: its parameters (by
name, in checks, scene files, gradients and ensembles), its per-contact
history (carried by partner across neighbour-list rebuilds), its contact
duration (the dt check) and its elastic energy (`jaxrot.energy`).
"""

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import config, laws
from jaxrot.laws import ContactLaw, param, params_dataclass
from helpers import scene_file
from jaxrot.vector import Vec3, dot, safe_norm


@params_dataclass
class SpringParams:
    k_n: Any = param(doc="normal spring constant [force / length]")
    gamma_n: Any = param(0.0, doc="normal damping [force / velocity]")
    k_t: Any = param(0.0, doc="tangential spring constant [force / length]")
    mu: Any = param(0.0, doc="Coulomb coefficient [dimensionless]")


@dataclasses.dataclass(frozen=True)
class TangentialSpring(ContactLaw):
    """Hooke spring-dashpot normal force and a Cundall-Strack tangential spring.

    The history xi (a Vec3 per contact) is the tangential displacement: each
    step it is turned into the contact's tangent plane and grows by v_s dt;
    F_t = -k_t xi, and at Coulomb slip (|F_t| > mu |F_n|) F_t and xi are
    rescaled to the cap.
    """

    friction: bool = True

    Params = SpringParams

    def init_history(self, shape, dtype):
        z = jnp.zeros(shape, dtype)
        return Vec3(z, z, z)

    def block(self, c, p, xi, dt):
        n = c.normal
        f_n = p.k_n * c.overlap - p.gamma_n * c.normal_velocity()
        force = n * f_n
        xi = Vec3(*xi)
        xi = xi - n * dot(n, xi) + c.surface_velocity() * dt
        f_t = xi * -p.k_t
        cap = p.mu * jnp.abs(f_n)
        size = safe_norm(f_t)
        scale = jnp.where(size > cap, cap / jnp.where(size > 0, size, 1.0), 1.0)
        return force + f_t * scale, f_t * scale, xi * scale

    def contact_duration(self, params, mass_i, mass_j=math.inf, radius_i=None, radius_j=None):
        return laws.contact_duration(jaxrot.ContactParams(k_n=params.k_n, gamma_n=params.gamma_n), mass_i, mass_j)

    def elastic_energy(self, c, p, xi=()):
        return jnp.where(c.mask, 0.5 * p.k_n * c.overlap**2 + 0.5 * p.k_t * dot(xi, xi), 0.0)


@dataclasses.dataclass(frozen=True)
class Forgetful(TangentialSpring):
    """The same law with a history that a rebuild drops: what the test below must tell apart."""

    def remap_history(self, history, old_idx, new_idx):
        z = jnp.zeros(new_idx.shape, history[0].dtype)
        return Vec3(z, z, z)


@pytest.fixture
def registered(monkeypatch):
    monkeypatch.setitem(laws.REGISTRY, "tangential_spring", TangentialSpring)  # the one registry line


K_N, M = 1e4, 1.0
T_C = math.pi * math.sqrt(0.5 * M / K_N)  # an undamped pair of unit masses
DT = T_C / 100


def _passing_scene(skin, law):
    """Sphere 0 passes 1.05 from sphere 1 at speed 10, entering its neighbour list;
    1 and 2 collide obliquely meanwhile, so their tangential springs are loaded while the lists change."""
    radius = np.full(3, 0.5)
    scene = jaxrot.Scene(radius, np.full(3, M), dt=DT, skin=skin, law=law, capacity=4)
    x = np.array([[-0.5, -1.05, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    v = np.array([[10.0, 0.0, 0.0], [0.5, 0.3, 0.0], [-0.5, -0.3, 0.0]])
    return scene, x, v


# undamped and sticking (mu large): the collision conserves energy, normal and tangential springs included
PARAMS = SpringParams(k_n=K_N, gamma_n=0.0, k_t=2 / 7 * K_N, mu=100.0)


def _run_passing(law, skin, record_energy=False):
    scene, x, v = _passing_scene(skin, law)
    state = scene.init(x, v, params=PARAMS)
    step = jaxrot.make_step(scene)
    # the total, and the tangential springs' part (each pair's spring is in both its rows; the
    # history is zero where there is no contact)
    energy = jax.jit(lambda s: (jaxrot.energy(scene, s, PARAMS)["total"],
                                0.25 * PARAMS.k_t * jnp.sum(dot(s.history[0], s.history[0]))))
    rows, rebuilds, energies = [], 0, []
    for _ in range(150):
        new = step(state, PARAMS)
        rebuilds += int(not np.array_equal(new.neighbors.reference_position, state.neighbors.reference_position))
        state = new
        rows.append(tuple(np.asarray(state.neighbors.idx[1]).tolist()))
        if record_energy:
            energies.append([float(e) for e in energy(state)])
    jaxrot.errors.check(state)
    return scene, state, rebuilds, rows, energies


@pytest.fixture(scope="module")
def passing():
    law = TangentialSpring()
    return {"fixed": _run_passing(law, 10.0), "rebuilt": _run_passing(law, 0.1, record_energy=True),
            "dropped": _run_passing(Forgetful(), 0.1)}


def test_history_follows_its_partner_across_rebuilds(passing):
    """A loaded tangential spring that spans neighbour-list rebuilds keeps its value: the run with
    rebuilds (and slots that move) equals one whose list never changes; a law whose history a
    rebuild drops does not."""
    _, reference, none, _, _ = passing["fixed"]
    _, state, rebuilds, rows, _ = passing["rebuilt"]
    assert none == 0 and rebuilds >= 5, (none, rebuilds)
    assert len(set(rows)) >= 2  # sphere 1's slots changed: 0 came and went
    assert float(jnp.max(jnp.abs(reference.x - state.x))) < 1e-12
    assert float(jnp.max(jnp.abs(reference.omega - state.omega))) < 1e-10
    # the springs were loaded (the oblique collision spins the spheres) and made a difference
    assert float(jnp.max(jnp.abs(state.omega))) > 0.1
    dropped = passing["dropped"][1]
    assert float(jnp.max(jnp.abs(dropped.omega - state.omega))) > 1e-3


def test_the_law_owns_its_parameters_and_energy(passing):
    scene = passing["rebuilt"][0]
    with pytest.raises(ValueError, match=r"takes SpringParams\(k_n=..., gamma_n=..., k_t=..., mu=...\)"):
        scene.check_params(jaxrot.ContactParams(k_n=K_N))
    with pytest.raises(ValueError, match="SpringParams.k_t = -1.0 is negative; k_t must be >= 0"):
        scene.check_params(SpringParams(k_n=K_N, k_t=-1.0))
    with pytest.raises(ValueError, match="SpringParams.mu = 'high' is a str"):
        SpringParams(k_n=K_N, mu="high")
    # the dt check asks the law: its contact duration is the Hooke spring's
    with pytest.raises(ValueError, match=f"t_c = {T_C / math.sqrt(1e5):.6g}"):
        scene.check_params(SpringParams(k_n=K_N * 1e5))

    # the energy asks the law: the total, with the normal and tangential springs' energies, stays
    # constant through the collision (sphere 0 only passes by, at constant speed) to within the
    # scheme's error (measured 3.7e-3 at dt = t_c/100, 1.9e-3 at t_c/200: first order, from the
    # explicit update of the spring), while the tangential spring holds up to 7.5 % of it
    total, tangential = np.array(passing["rebuilt"][4]).T
    pair = total - 0.5 * M * 10.0**2
    drift = (pair.max() - pair.min()) / pair[0]
    assert drift < 5e-3 and tangential.max() > 10 * drift * pair[0], (drift, tangential.max() / pair[0])


def test_gradient_by_the_law_s_parameter_name(passing):
    """d/dk_t of a rollout by AD equals a central finite difference (sticking throughout: smooth in k_t)."""
    scene = passing["rebuilt"][0]
    _, x, v = _passing_scene(0.1, scene.law)
    state = scene.init(x, v, params=PARAMS)

    def spin(k_t):
        final = jaxrot.rollout(scene, state, dataclasses.replace(PARAMS, k_t=k_t), 120)
        return final.omega[1, 2]

    k_t = PARAMS.k_t
    g = jax.grad(spin)(jnp.float64(k_t))
    h = 1e-4 * k_t
    fd = (spin(k_t + h) - spin(k_t - h)) / (2 * h)
    assert abs(float(g)) > 1e-6 and abs(float(g - fd)) < 1e-6 * abs(float(fd)), (g, fd)


def test_a_scene_file_names_the_law(registered, tmp_path):
    text = scene_file('law = "tangential_spring"\nk_n = 1e4\nk_t = 3e3\nmu = 0.5')
    path = tmp_path / "scene.toml"
    path.write_text(text)
    scene, x, v, params = config.build(config.load(path), tmp_path, path)
    assert type(scene.law) is TangentialSpring and params == SpringParams(k_n=1e4, k_t=3e3, mu=0.5)
    path.write_text(text.replace("mu = 0.5", "gamma_t = 0.5"))
    with pytest.raises(config.ConfigError, match=r"unknown key 'contact.gamma_t' in \[contact\]; allowed keys: law, "
                                                  r"k_n, gamma_n, k_t, mu"):
        config.load(path)
    path.write_text(text.replace('"tangential_spring"', '"hertz"'))
    with pytest.raises(config.ConfigError, match=r"'contact.law' = 'hertz' is not a registered contact law"):
        config.load(path)


def test_a_scene_holds_no_caches_and_is_freed():
    """Scene is data: its compiled functions live in jaxrot.cache, which lets the scene go when the user
    drops it (and them)."""
    import gc
    import weakref

    scene = jaxrot.Scene(np.full(2, 0.5), np.ones(2), dt=1e-4)
    params = jaxrot.ContactParams(k_n=1e4, gamma_n=1.0, gamma_t=1.0, mu=0.3)
    state = scene.init(np.array([[0.0, 0, 0], [0.99, 0, 0]]), params=params)
    state = jaxrot.make_step(scene)(state, params)
    state = jaxrot.run(scene, state, params, n_steps=10)
    assert not any(isinstance(v, dict) for v in vars(scene).values())
    ref = weakref.ref(scene)
    del scene, state
    gc.collect()
    assert ref() is None


def test_a_scene_refuses_what_is_not_a_law_and_switches_it_would_ignore():
    with pytest.raises(ValueError, match="is not a contact law: subclass jaxrot.laws.ContactLaw"):
        jaxrot.Scene([0.5], [1.0], dt=1e-3, law=object())
    with pytest.raises(ValueError, match="give the law's own switches"):
        jaxrot.Scene([0.5], [1.0], dt=1e-3, law=TangentialSpring(), friction=False)
