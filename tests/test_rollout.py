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


def _loss(gamma_n, checkpoint):
    params = jaxrot.ContactParams(k_n=1e4, gamma_n=gamma_n, gamma_t=3.0, mu=0.3)
    final = jaxrot.rollout(SCENE, STATE, params, 400, checkpoint=checkpoint)
    return jnp.sum(final.v**2) + jnp.sum(final.omega**2)


def test_checkpointing_gives_the_same_gradient():
    grads = [jax.jit(jax.grad(lambda g: _loss(g, c)))(10.0) for c in (None, "step", 20)]
    assert float(grads[0]) != 0.0
    np.testing.assert_allclose(grads[1:], grads[0], rtol=1e-12)
    h = 1e-5
    fd = (_loss(10.0 + h, None) - _loss(10.0 - h, None)) / (2 * h)
    assert float(grads[0]) == pytest.approx(float(fd), rel=1e-6)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(checkpoint=30), r"checkpoint = 30: give None, 'step', or a block length that divides n_steps = 400"),
        (dict(checkpoint=20, record_every=40), "and equals record_every = 40"),
        (dict(checkpoint="chunk"), "checkpoint = 'chunk'"),
    ],
)
def test_bad_checkpoint(kw, match):
    with pytest.raises(ValueError, match=match):
        jaxrot.rollout(SCENE, STATE, PARAMS, 400, **kw)
