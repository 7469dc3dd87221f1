"""Ensembles: a batched run equals its members run one by one; shared capacity, gradients, devices."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot
from jaxrot import ensemble, errors

# Three unit spheres of radius 0.5 in free space: spheres 0 and 1 meet obliquely
# (offset 0.3 in y, so friction spins them), sphere 2 is a bystander. Members
# differ in the initial gap (so they collide at different times) and in mu and
# the damping. dt = 4e-4 is about t_c / 55.
SCENE = jaxrot.Scene(np.full(3, 0.5), np.ones(3), dt=4e-4)
GAPS = np.array([0.02, 0.06, 0.10, 0.14])
MU = np.array([0.05, 0.2, 0.5, 1.0])
GAMMA_N = np.array([2.0, 5.0, 10.0, 20.0])
GAMMA_T = np.array([1.0, 3.0, 10.0, 30.0])
PARAMS = jaxrot.ContactParams(k_n=1e4, gamma_n=jnp.asarray(GAMMA_N), gamma_t=jnp.asarray(GAMMA_T), mu=jnp.asarray(MU))
V = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 0.1]])
N_STEPS = 300  # contact starts at gap / 2 = 0.01 .. 0.07 time units = 25 .. 175 steps and lasts ~55


def positions(gap, far=3.0):
    return np.array([[0.0, 0, 0], [1.0 + gap, 0.3, 0], [far, 0, 0]])


# jitted once at module level, so that repeated calls with equal shapes share one compilation
rollout = jax.jit(jaxrot.rollout, static_argnums=(0, 3), static_argnames="record_every")
ensemble_rollout = jax.jit(ensemble.rollout, static_argnums=(0, 3), static_argnames=("record_every", "group_size"))

MEMBERS = [SCENE.init(positions(g), V, params=ensemble.member(PARAMS, i)) for i, g in enumerate(GAPS)]
STATES = ensemble.stack_states(SCENE, MEMBERS)


def assert_states_close(batched, i, single, atol=1e-12):
    for name in ("x", "v", "q", "omega", "force", "torque"):
        np.testing.assert_allclose(getattr(batched, name)[i], getattr(single, name), rtol=0, atol=atol, err_msg=name)
    assert int(batched.step[i]) == int(single.step)


def test_run_equals_members_one_by_one():
    out, traj = ensemble.run(SCENE, STATES, PARAMS, N_STEPS, record_every=10, chunk_steps=150)
    assert traj.x.shape == (4, N_STEPS // 10, 3, 3)
    first_contact = []
    for i in range(len(GAPS)):
        single, single_traj = jaxrot.run(SCENE, MEMBERS[i], ensemble.member(PARAMS, i), N_STEPS, record_every=10)
        assert_states_close(out, i, single)
        np.testing.assert_allclose(traj.omega[i], single_traj.omega, rtol=0, atol=1e-12)
        distance = np.linalg.norm(traj.x[i, :, 1] - traj.x[i, :, 0], axis=-1)
        first_contact.append(int(np.argmax(distance < 1.0)))
    # the members really differ: contacts start at different frames, and the spin left by friction differs
    assert len(set(first_contact)) == len(GAPS) and min(first_contact) > 0
    spin = np.abs(np.asarray(out.omega[:, 0, 2]))
    assert np.all(spin > 1e-3) and len(set(np.round(spin, 6))) == len(GAPS)


def test_rollout_sweep_of_params_from_one_state():
    """One unbatched state, batched params: a sweep; rollout is the same scan as run."""
    out, traj = ensemble_rollout(SCENE, MEMBERS[0], PARAMS, N_STEPS, record_every=50)
    assert out.x.shape == (4, 3, 3) and traj.v.shape == (4, 6, 3, 3)
    for i in range(len(MU)):
        single, single_traj = rollout(SCENE, MEMBERS[0], ensemble.member(PARAMS, i), N_STEPS, record_every=50)
        assert_states_close(out, i, single)
        np.testing.assert_allclose(traj.v[i], single_traj.v, rtol=0, atol=1e-12)
    assert np.ptp(np.asarray(out.omega[:, 0, 2])) > 1e-3  # mu and gamma_t matter


@pytest.mark.parametrize("group_size", [2, 4], ids=["groups of 2", "one group of all (vmapped)"])
def test_grouping_does_not_change_the_result(group_size):
    """Members stepped one at a time (the CPU default), in groups, or all vmapped at once agree."""
    one_at_a_time = ensemble_rollout(SCENE, STATES, PARAMS, N_STEPS, group_size=1)
    grouped = ensemble_rollout(SCENE, STATES, PARAMS, N_STEPS, group_size=group_size)
    for i, member in enumerate(MEMBERS):
        assert_states_close(grouped, i, ensemble.member(one_at_a_time, i))
    assert ensemble.default_group_size(4) == (1 if jax.default_backend() == "cpu" else 4)


@pytest.mark.parametrize(
    "group_size, match",
    [(3, r"group_size = 3 does not divide the 4 members; use a divisor of 4 \(e.g. 2\)"),
     (0, r"group_size = 0; give a whole number of members >= 1"),
     (1.5, r"group_size = 1.5; give a whole number")],
)
def test_bad_group_size(group_size, match):
    with pytest.raises(ValueError, match=match):
        ensemble.rollout(SCENE, STATES, PARAMS, 10, group_size=group_size)
    with pytest.raises(ValueError, match=match):
        ensemble.run(SCENE, STATES, PARAMS, 10, group_size=group_size)


def test_overflow_in_one_member_grows_the_capacity_for_all():
    # Every member starts with no neighbours in reach (centres 1.33 apart > cutoff + skin
    # = 1.25: capacity 0); only member 1's spheres 0 and 1 approach, so only its list overflows.
    # (a capacity measured at the start, Scene(capacity_multiplier=1.0), instead of the bound: N - 1 = 2)
    tight = jaxrot.Scene(np.full(3, 0.5), np.ones(3), dt=4e-4, capacity_multiplier=1.0)
    v_still = np.zeros((3, 3))
    members = [tight.init(positions(0.3), V if i == 1 else v_still, params=ensemble.member(PARAMS, i)) for i in range(4)]
    small = ensemble.stack_states(tight, members)
    assert small.neighbors.idx.shape == (4, 3, 0)
    out = ensemble.run(tight, small, PARAMS, 600, chunk_steps=200)
    # the run can only have grown the list on an overflow: member 1's pair came into reach
    assert out.neighbors.idx.shape == (4, 3, 2)
    # the same run with the default capacity (the bound, N - 1 = 2 slots here) never overflows
    roomy_members = [SCENE.init(np.asarray(m.x), np.asarray(m.v), params=ensemble.member(PARAMS, i))
                     for i, m in enumerate(members)]
    roomy = ensemble.run(SCENE, ensemble.stack_states(SCENE, roomy_members), PARAMS, 600, chunk_steps=200)
    assert roomy.neighbors.idx.shape == (4, 3, 2)
    for i in range(len(GAPS)):
        assert_states_close(out, i, ensemble.member(roomy, i))
    assert float(jnp.abs(out.v[1, 0, 0] - V[0, 0])) > 0.1  # member 1 did collide


@jax.jit
def _member_loss(params, state):
    final = jaxrot.rollout(SCENE, state, params, 150)
    return jnp.sum(final.v**2) + jnp.sum(final.omega**2)


def test_batched_gradients_equal_member_gradients():
    roomy = ensemble.stack_states(SCENE, MEMBERS, extra_capacity=2)
    grad = jax.jit(jax.grad(_member_loss))
    per_member = [grad(ensemble.member(PARAMS, i), ensemble.member(roomy, i)) for i in range(4)]

    def total_loss(params):
        final = ensemble.rollout(SCENE, roomy, params, 150)
        return jnp.sum(final.v**2) + jnp.sum(final.omega**2)

    batched = jax.jit(jax.grad(total_loss))(PARAMS)  # one gradient per member, one call
    every_leaf_batched = jax.tree_util.tree_map(lambda p: jnp.broadcast_to(p, (4,)), PARAMS)
    vmapped = jax.jit(jax.vmap(jax.grad(_member_loss)))(every_leaf_batched, roomy)
    for name in ("gamma_n", "gamma_t", "mu"):
        want = np.array([getattr(g, name) for g in per_member])
        np.testing.assert_allclose(getattr(batched, name), want, rtol=1e-10, atol=0, err_msg=name)
        np.testing.assert_allclose(getattr(vmapped, name), want, rtol=1e-10, atol=0, err_msg=name)
    assert np.all(np.abs([g.gamma_n for g in per_member[:2]]) > 0)  # members 0, 1 collided within 150 steps


def test_error_names_the_member_and_keeps_the_last_good_batch():
    # member 2 is thrown at sphere 0 from 2 away so fast (relative speed 150, 0.06 per step) that its
    # overlap passes max_overlap R = 0.15 within three steps of contact, some 33 steps in: an
    # unresolved collision (fatal)
    v = np.stack([V, V, V * 75, V])
    gaps = [2.0 if i == 2 else g for i, g in enumerate(GAPS)]
    states = ensemble.stack_states(SCENE, [SCENE.init(positions(g, far=6.0), v[i]) for i, g in enumerate(gaps)])
    with pytest.raises(jaxrot.SimulationError, match=r"ensemble member 2 stopped at step \d+ .*too fast for dt") as info:
        ensemble.run(SCENE, states, PARAMS, N_STEPS, chunk_steps=10)
    err = info.value
    assert err.members == [2] and err.error & errors.UNRESOLVED_CONTACT
    assert np.all(np.asarray(err.state.error) == 0)
    steps = np.asarray(err.state.step)
    assert np.all(steps == steps[0]) and steps[0] % 10 == 0 and steps[0] > 0


@pytest.mark.parametrize(
    "states, params, match",
    [
        (STATES, jaxrot.ContactParams(k_n=1e4, mu=jnp.ones(3)), r"mismatched sizes \(states: 4, params.mu: 3\)"),
        (STATES, jaxrot.ContactParams(k_n=1e4, gamma_n=jnp.ones(4), mu=jnp.ones(5)),
         r"params.gamma_n: 4, params.mu: 5\); every batched input needs the same number of members"),
        (MEMBERS[0], jaxrot.ContactParams(k_n=1e4), "neither states nor params have a batch axis"),
        (STATES, jaxrot.ContactParams(k_n=jnp.ones((4, 2))), r"params.k_n has shape \(4, 2\); give a scalar"),
    ],
)
def test_bad_batch_axes(states, params, match):
    with pytest.raises(ValueError, match=match):
        ensemble_rollout(SCENE, states, params, 10)


def test_run_checks_each_member():
    bad = jaxrot.ContactParams(k_n=1e4, mu=jnp.array([0.1, 0.2, -0.3, 0.4]))
    with pytest.raises(ValueError, match=r"member 2: ContactParams.mu = -0.3 is negative"):
        ensemble.run(SCENE, STATES, bad, 10)
    with pytest.raises(ValueError, match="states is a ndarray; give a State"):
        ensemble.run(SCENE, np.zeros((4, 3, 3)), PARAMS, 10)


SHARDED_SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    assert len(jax.devices()) == 2, jax.devices()
    import jaxrot
    from jaxrot import ensemble
    scene = jaxrot.Scene(np.full(3, 0.5), np.ones(3), dt=4e-4, capacity_multiplier=1.0)
    params = jaxrot.ContactParams(k_n=1e4, gamma_n=np.array([2.0, 5, 10, 20]), gamma_t=3.0,
                                  mu=np.array([0.05, 0.2, 0.5, 1.0]))
    v = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 0]])
    # out of reach at first (capacity 0): the sharded run must grow the list (to N - 1 = 2)
    members = [scene.init(np.array([[0.0, 0, 0], [1.3 + 0.05 * i, 0.3, 0], [6.0, 0, 0]]), v) for i in range(4)]
    states = ensemble.stack_states(scene, members)
    s, p = ensemble.shard(states, params)
    sharded = ensemble.run(scene, s, p, 500, chunk_steps=250)
    plain = ensemble.run(scene, ensemble.stack_states(scene, members, extra_capacity=2), params, 500, chunk_steps=250)
    assert states.neighbors.idx.shape[-1] == 0 and sharded.neighbors.idx.shape[-1] == 2
    assert abs(float(plain.v[0, 0, 0]) - 1.0) > 0.1  # member 0 collided
    for a in (sharded.x, sharded.omega, sharded.neighbors.idx):
        assert len(a.sharding.device_set) == 2, a.sharding
        assert sorted(sh.data.shape[0] for sh in a.addressable_shards) == [2, 2]
    for name in ("x", "v", "q", "omega"):
        np.testing.assert_allclose(getattr(sharded, name), getattr(plain, name), rtol=0, atol=1e-12)
    try:
        ensemble.shard(ensemble.stack_states(scene, [scene.init(np.asarray(states.x[i])) for i in range(3)]),
                       jaxrot.ContactParams(k_n=1e4))
    except ValueError as e:
        assert "a batch of 3 members does not divide over 2 devices; use a multiple of 2" in str(e), e
    else:
        raise AssertionError("no ValueError for 3 members on 2 devices")
    print("SHARDED OK")
    """
)


def test_sharded_over_two_host_devices():
    # the run's XLA flags (tests/conftest.py's among them) and two host devices
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip())
    proc = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "SHARDED OK" in proc.stdout, proc.stdout[-3000:] + proc.stderr[-3000:]
