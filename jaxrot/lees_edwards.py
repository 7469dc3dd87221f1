"""Lees-Edwards boundaries: a periodic box whose images across one face slide, for simple shear.

The images of the box one edge L_g up the gradient axis move along the flow
axis at U = rate L_g relative to it (Lees & Edwards 1972): at time t the image
k boxes up sits k (s(t), L_g) away, s(t) = U t modulo L_f. A sphere leaving
through the upper face comes back through the lower one moved by -s along the
flow and with its flow velocity less U (and the other way round), so a bed
with no walls shears homogeneously at `rate`, the box's mean velocity profile
u_f = rate (x_g - L_g / 2).

What each module does with it:
- the drift wraps positions and velocities (`wrap`), in place of the plain
  periodic wrap;
- a neighbour list records each pair's image count k (-1, 0, 1) at its
  rebuild and the step it was built at; a pair's separation is then its
  offset then, the displacements since, and k times how far the images slid
  since (`slid`), and its partner's image moves at k U (`pair_images`);
- a sphere's displacement since the rebuild counts the slide of the image it
  crossed into (`jaxrot.contacts.minimum_image` with a `Slide`);
- the rebuild searches the cells of the slid image row across the face, and
  the list is rebuilt when 2 max|d| + |slid| passes the skin.

The shift is kept as a fixed-point phase of the flow edge, an unsigned
integer of the dtype's width (32 bits in float32, 64 in float64) advanced by
a whole number of units per step, so that s(step) is exact modular integer
arithmetic at any step count and every use of it agrees to the last bit; U
is the velocity of that phase (`velocity`), rate L_g to 2^-bits L_f / dt.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

AXES = {"x": 0, "y": 1, "z": 2}


def _axis(value, name):
    if isinstance(value, str) and value in AXES:
        return AXES[value]
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and 0 <= value <= 2:
        return int(value)
    raise ValueError(f"LeesEdwards {name} = {value!r}; give an axis: 'x', 'y', 'z' (or 0, 1, 2).")


@dataclasses.dataclass(frozen=True)
class LeesEdwards:
    """Simple shear of a periodic box: the flow velocity grows at `rate` along the gradient axis.

    Args:
      rate: the shear rate du_f/dx_g [1 / time], any finite number (0: a
        plain periodic box, the images still).
      flow: the axis the images slide along ("x", "y", "z" or 0, 1, 2).
      gradient: the axis across whose faces they slide (not the flow's).
    """

    rate: float
    flow: object = "x"
    gradient: object = "z"

    def __post_init__(self):
        rate = self.rate
        if isinstance(rate, bool) or not isinstance(rate, (int, float, np.integer, np.floating)) or not np.isfinite(rate):
            raise ValueError(f"LeesEdwards rate = {rate!r} must be a finite number (the shear rate, 1 / time).")
        flow, gradient = _axis(self.flow, "flow"), _axis(self.gradient, "gradient")
        if flow == gradient:
            raise ValueError(f"LeesEdwards flow and gradient are both axis {'xyz'[flow]!r}; the images slide along "
                             "the flow across the gradient's faces: give two different axes.")
        object.__setattr__(self, "rate", float(rate))
        object.__setattr__(self, "flow", flow)
        object.__setattr__(self, "gradient", gradient)

    def profile(self, x, box):
        """The shear's mean velocity at positions x (N, 3) in the box: rate (x_g - L_g / 2) along the flow,
        (N, 3) numpy; add it to a start's velocities for a bed already in steady shear."""
        x = np.asarray(x, float)
        v = np.zeros_like(x)
        v[:, self.flow] = self.flow_speed(x, box)
        return v

    def flow_speed(self, x, box):
        """rate (x_g - L_g / 2), (N,), of positions x (N, 3) (numpy or JAX): the mean flow's speed."""
        return self.rate * (x[:, self.gradient] - 0.5 * float(np.asarray(box, float)[self.gradient]))

    def describe(self):
        return f"Lees-Edwards rate {self.rate:g}, flow {'xyz'[self.flow]}, gradient {'xyz'[self.gradient]}"

    # ---- the phase: s(step) = phase(step) L_f / 2^bits ------------------------------

    @staticmethod
    def _bits(dtype):
        return 64 if np.dtype(dtype) == np.float64 else 32

    def _unit(self, box, dt, dtype):
        """(phase per step A, a Python int, the unsigned dtype, L_f / 2^bits)."""
        bits = self._bits(dtype)
        side = float(box[self.flow])
        per_step = self.rate * float(box[self.gradient]) * dt / side  # in flow edges, exact in float64
        a = int(round((per_step % 1.0) * 2.0**bits)) % 2**bits
        return a, (jnp.uint64 if bits == 64 else jnp.uint32), side / 2.0**bits

    def velocity(self, box, dt, dtype):
        """U: the velocity of the image one box up relative to the box (a float, the phase's own: rate L_g
        to within L_f 2^-bits / dt)."""
        a, _, unit = self._unit(box, dt, dtype)
        signed = a - 2**self._bits(dtype) if a >= 2 ** (self._bits(dtype) - 1) else a
        return signed * unit / dt

    def _phase(self, box, dt, steps, dtype):
        a, unsigned, _ = self._unit(box, dt, dtype)
        # modular integer arithmetic: exact for any step count (negative differences wrap too)
        return jnp.asarray(a, unsigned) * jnp.asarray(steps).astype(jnp.int32 if unsigned == jnp.uint32 else jnp.int64
                                                                   ).astype(unsigned)

    def shift(self, box, dt, step, dtype):
        """s(step) in [0, L_f): how far the image one box up has slid along the flow, a scalar of dtype."""
        _, _, unit = self._unit(box, dt, dtype)
        return self._phase(box, dt, step, dtype).astype(dtype) * jnp.asarray(unit, dtype)

    def slid(self, box, dt, steps, dtype):
        """s(step + steps) - s(step), the signed distance the images slide in `steps` steps (< L_f / 2)."""
        _, unsigned, unit = self._unit(box, dt, dtype)
        signed = jnp.int64 if unsigned == jnp.uint64 else jnp.int32
        return jax.lax.bitcast_convert_type(self._phase(box, dt, steps, dtype), signed).astype(dtype) * jnp.asarray(
            unit, dtype)

    def at(self, box, dt, step, dtype):
        """The `Slide` of the images at `step`."""
        return Slide(self.flow, self.gradient, self.shift(box, dt, step, dtype))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Slide:
    """The images' slide at one instant: the image k boxes up the gradient axis is k (shift, L_g) away."""

    flow: int = dataclasses.field(metadata=dict(static=True))
    gradient: int = dataclasses.field(metadata=dict(static=True))
    shift: jax.Array = 0.0


def unslide(components, box, slide):
    """Separations (d_x, d_y, d_z) (arrays) measured to the image they are nearest to along the gradient,
    and that image's count k = round(d_g / L_g): d_g - k L_g, d_f - k s; the other axis as it was.
    Minimum image along the other axes is still to be taken (`jaxrot.contacts.minimum_image`)."""
    d = list(components)
    side = jnp.asarray(box[slide.gradient], d[slide.gradient].dtype)
    k = jnp.round(d[slide.gradient] / side)  # round, not floor: the image of -d is -k, pair forces antisymmetric
    d[slide.gradient] = d[slide.gradient] - k * side
    d[slide.flow] = d[slide.flow] - k * slide.shift
    return d, k


def wrap(x, v, box, slide, velocity, x_lo=None):
    """(x, x_lo, v) with the spheres outside the box brought back, x_lo None in float64.

    Across a gradient face a sphere moves by -k (s, L_g) and its flow velocity
    by -k U (k the boxes it passed, `floor`), then every axis is wrapped
    periodically; with x_lo (float32) the moves are compensated sums, as the
    plain wrap's (`jaxrot.integrate.drift`).
    """
    from jaxrot.integrate import compensated_add, periodic_wrap

    side = jnp.asarray(box, x.dtype)
    k = jax.lax.stop_gradient(jnp.floor(x[:, slide.gradient] / side[slide.gradient]))
    move = jnp.zeros_like(x).at[:, slide.gradient].set(-k * side[slide.gradient]).at[:, slide.flow].set(
        -k * jax.lax.stop_gradient(slide.shift))
    v = v.at[:, slide.flow].add(-k * jnp.asarray(velocity, v.dtype))
    x, x_lo = (x + move, None) if x_lo is None else compensated_add(x, x_lo, move)
    return (*periodic_wrap(x, box, x_lo), v)


def pair_images(scene, neighbors, step, dtype):
    """(offset (3, N, K), image velocity (3, N, K)) of the list's pairs at `step`: the offsets at the
    rebuild moved by -k times the slide since, and the velocity k U ê_f of each partner's image relative
    to the partner (k the pair's image count, `NeighborList.image`). The list's own terms without
    Lees-Edwards boundaries (image velocity None)."""
    le = scene.lees_edwards
    if le is None:
        return neighbors.offset, None
    k = neighbors.image.astype(dtype)
    slid = le.slid(scene.box, scene.dt, step - neighbors.built_at, dtype)
    return neighbors.offset.at[le.flow].add(-k * slid), _image_velocity(scene, k, dtype)


def _image_velocity(scene, k, dtype):
    """(3, N, K): k U along the flow, the velocity of the image k boxes up relative to the box."""
    le = scene.lees_edwards
    u = jnp.asarray(le.velocity(scene.box, scene.dt, dtype), dtype)
    return jnp.zeros((3,) + k.shape, dtype).at[le.flow].set(k * u)


def pair_terms_now(scene, x, idx, step):
    """(zero displacements (N, 3), offsets (3, N, K), image velocities (3, N, K) or None) of positions x at
    `step` for any dense index idx (N, K): what `jaxrot.contacts.pair_contacts` takes for a list built
    there (image velocities None without Lees-Edwards boundaries)."""
    from jaxrot.contacts import pair_offsets_now
    from jaxrot.neighbors import pair_offsets

    le = scene.lees_edwards
    if le is None:
        return (*pair_offsets_now(x, idx, scene.box), None)
    offset, k = pair_offsets(x, idx, scene.box, le.at(scene.box, scene.dt, step, x.dtype))
    return jnp.zeros_like(x), offset, _image_velocity(scene, k.astype(x.dtype), x.dtype)
