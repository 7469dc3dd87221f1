"""What a step does under `jax.vmap`: decisions that stay decisions for a batch of members.

Under `vmap`, a `lax.cond` whose predicate is batched becomes a `select` that
evaluates both branches for every member. Two decisions in a step must not
suffer that:

- skipping work nobody needs (pair-slot blocks that no row uses, cell slots
  that no cell uses): `any_member(pred)` is `pred` for one member and, under
  `vmap`, the OR over the members, unbatched, so the `cond` stays a `cond`;
  its branch must then be right for every member, which holds for blocks that
  add zero where they are empty;
- the neighbour-list rebuild, which each member must take exactly when it
  would alone: `per_member(f)` makes `f` run member by member under `vmap`
  on a CPU (`lax.map`, each member's own `cond`s unbatched, its arrays in
  cache), and batched elsewhere (a GPU wants the whole batch at once).

Both are `jax.custom_batching.custom_vmap` rules. Their inputs must carry no
derivative (integer slots, positions under `stop_gradient`, booleans):
`custom_vmap` has no reverse-mode rule.
"""

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap


def block_bounds(width, first, double_after=None):
    """[(k0, k1), ...] covering range(width): blocks of `first` up to slot double_after, then
    blocks that double (blocks of `first` throughout if double_after is None).

    The slots of a front-packed table (a row's entries first) are worked in
    these blocks, each only if some row reaches it: the work is that of the
    slots in use rounded up to a block, and each block is one more copy of
    its work to compile and one more `cond` to pay per step, so past the
    counts that matter (a dense packing's 12 contacts) the blocks grow.
    """
    bounds, k0, size = [], 0, first
    while k0 < width:
        bounds.append((k0, min(width, k0 + size)))
        k0 += size
        if double_after is not None and k0 >= double_after:
            size = k0
    return bounds


@custom_vmap
def any_member(pred):
    """`pred` (a bool scalar); under `vmap`, True if it holds for any member (unbatched)."""
    return pred


@any_member.def_vmap
def _any_member_rule(axis_size, in_batched, pred):
    (batched,) = in_batched
    return (jnp.any(pred) if batched else pred), False


def _broadcast(args, in_batched, axis_size):
    return jax.tree_util.tree_map(
        lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)), args, in_batched
    )


def sequential_on_cpu():
    return jax.default_backend() == "cpu"


def per_member(f, batched=None, needed=None, unchanged=None):
    """`f(*args)`, which under `vmap` runs once per member on a CPU (a `lax.map`), batched elsewhere.

    `f` must be pure and its arguments free of derivatives. Nested `vmap`s
    recurse: each member's call goes through the same rule. `batched(*args)`
    (arguments with a leading member axis) is what runs elsewhere; default
    `jax.vmap(f)`. With `needed(*member_args)` (a bool scalar) and
    `unchanged(*args)` (f's output where no member needs it), the members'
    `lax.map` runs only on the steps where some member needs it (a map's
    every step costs a copy of all members' outputs).
    """
    wrapped = custom_vmap(f)
    batched = batched or jax.vmap(f)

    @wrapped.def_vmap
    def rule(axis_size, in_batched, *args):
        args = _broadcast(args, tuple(in_batched), axis_size)
        if sequential_on_cpu():
            each = lambda: jax.lax.map(lambda member: wrapped(*member), args)
            if needed is None:
                out = each()
            else:
                out = jax.lax.cond(jnp.any(jax.vmap(needed)(*args)), each, lambda: unchanged(*args))
        else:
            out = batched(*args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return wrapped
