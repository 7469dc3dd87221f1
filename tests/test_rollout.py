"""The differentiable rollout: same states as run, checkpointing changes memory, not results."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrot

SCENE = jaxrot.Scene(np.full(2, 0.5), np.ones(2), dt=2e-4)
X = np.array([[0.0, 0, 0], [1.05, 0.2, 0]])
V = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
PARAMS = jaxrot.ContactParams(k_n=1e4, gamma_n=10.0, gamma_t=3.0, mu=0.3)
STATE = SCENE.init(X, V, params=PARAMS)


def test_rollout_equals_run():
    a, traj_a = jaxrot.rollout(SCENE, STATE, PARAMS, 400, record_every=40)
    b, traj_b = jaxrot.run(SCENE, STATE, PARAMS, 400, record_every=40, chunk_steps=120)
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))
    np.testing.assert_array_equal(np.asarray(traj_a.omega), np.asarray(traj_b.omega))


# The pure-JAX pair forces: the memory account below is of their stored intermediates (the default
# compiled kernel's reverse loop stores none per pair, so checkpointing has little to save there).
JAX_SCENE = jaxrot.Scene(np.full(2, 0.5), np.ones(2), dt=2e-4, pair_kernel="jax")
JAX_STATE = JAX_SCENE.init(X, V, params=PARAMS)


def _loss(gamma_n, checkpoint, scene=JAX_SCENE, state=JAX_STATE):
    params = jaxrot.ContactParams(k_n=1e4, gamma_n=gamma_n, gamma_t=3.0, mu=0.3)
    final = jaxrot.rollout(scene, state, params, 400, checkpoint=checkpoint)
    return jnp.sum(final.v**2) + jnp.sum(final.omega**2)


CHECKPOINTS = (None, "step", 20, (100, 10, 1))


def test_checkpointing_gives_the_same_gradient_and_less_memory():
    compiled = [jax.jit(jax.grad(lambda g, c=c: _loss(g, c))).lower(10.0).compile() for c in CHECKPOINTS]
    grads = [float(f(10.0)) for f in compiled]
    assert grads[0] != 0.0
    np.testing.assert_allclose(grads[1:], grads[0], rtol=1e-12)
    h = 1e-5
    fd = (_loss(10.0 + h, None) - _loss(10.0 - h, None)) / (2 * h)
    assert grads[0] == pytest.approx(float(fd), rel=1e-6)
    # the default scene (the compiled kernel) gives the same gradient with and without checkpoints
    kernel = [float(jax.grad(lambda g, c=c: _loss(g, c, SCENE, STATE))(10.0)) for c in (None, (100, 10, 1))]
    assert SCENE.pair_kernel == "cpu"
    np.testing.assert_allclose(kernel, grads[0], rtol=1e-10)
    # XLA's own account of the scratch memory of each compiled gradient (bytes): keeping
    # every step's intermediates > one state per step > blocks of 20 > nested blocks, per-step recompute.
    # A stored state includes its neighbour list (slots and pair offsets, at the bound capacity), so
    # the first is less far above the second than without them: measured 1.6x, asserted above 1.4x.
    temp = [f.memory_analysis().temp_size_in_bytes for f in compiled]
    assert temp[0] > 1.4 * temp[1] > 0
    assert temp[1] > 2 * temp[3] and temp[2] > temp[3]
    assert temp[3] < 0.1 * temp[0]


def test_nested_checkpointing_records_the_same_frames():
    a, traj_a = jaxrot.rollout(SCENE, STATE, PARAMS, 400, record_every=40)
    b, traj_b = jaxrot.rollout(SCENE, STATE, PARAMS, 400, record_every=40, checkpoint=(40, 8, 1))
    np.testing.assert_array_equal(np.asarray(a.v), np.asarray(b.v))
    np.testing.assert_array_equal(np.asarray(traj_a.x), np.asarray(traj_b.x))
    assert len(traj_b) == 10


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(checkpoint=30), r"checkpoint = 30: give None, 'step', or a block length that divides n_steps = 400"),
        (dict(checkpoint=20, record_every=40), "and equals record_every = 40"),
        (dict(checkpoint="chunk"), "checkpoint = 'chunk'"),
        (dict(checkpoint=()), r"checkpoint = \(\) is empty; give e.g. \(100, 1\)"),
        (dict(checkpoint=(100, 30)), r"block length 30 must be smaller than 100 and divide it"),
        (dict(checkpoint=(100, 200)), r"block length 200 must be smaller than 100"),
        (dict(checkpoint=(100, 0)), r"checkpoint = \(100, 0\): every block length must be a whole number >= 1"),
        (dict(checkpoint=(30, 1)), r"its first block length 30 must divide n_steps = 400"),
        (dict(checkpoint=(20, 1), record_every=40), r"first block length 20 must divide n_steps = 400 and equal record_every = 40"),
    ],
)
def test_bad_checkpoint(kw, match):
    with pytest.raises(ValueError, match=match):
        jaxrot.rollout(SCENE, STATE, PARAMS, 400, **kw)
