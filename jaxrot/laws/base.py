"""What a contact law provides: the `ContactLaw` base class and its parameter pytrees.

A law is a frozen dataclass whose fields are static options (switches such as
`friction`, never parameters) subclassing `ContactLaw`. It owns everything
specific to it, so that nothing else in the package names its parameters:

- `Params`: the class of its parameter pytree, a dataclass decorated with
  `params_dataclass`; each field is one differentiable parameter (a scalar,
  or with species an (S, S) table that `jaxrot.materials` gathers to
  per-contact arrays before `block` sees it: write the law elementwise), with
  its physical domain in the field's metadata (`param(..., domain=">= 0")`).
- `block(contacts, params, history, dt) -> (force, f_t, history)`: the
  physics of one block of candidate contacts (`jaxrot.contacts.Contacts`,
  shape S) over a step dt: the force on sphere i (a `jaxrot.vector.Vec3` of S
  arrays), its tangential part F_t (the torque is -arm x_hat x F_t; None
  without friction) and the new history. A law with torques of its own
  (rolling, twisting resistance) returns `(force, f_t, history, torque)`,
  torque a Vec3 added to that of F_t on sphere i. Non-contacts (`contacts.mask` False) may hold anything: the
  force module zeroes them, and resets their history (`forget`).
- `contact_duration(params, mass_i, mass_j, radius_i, radius_j)`: the
  duration of a collision of that pair (a wall: mass_j = inf, radius_j None),
  for the scene's refusal of a dt above a tenth of it.
- `elastic_energy(contacts, params, history) -> S`: the energy stored in each
  candidate contact (for `jaxrot.energy`); zero where mask is False.

and may override, where the defaults here do not fit:

- `init_history(shape, dtype)`: the per-contact state at the start for a block
  of candidates of `shape` ((N, K) pairs or (N, W) walls), a pytree of arrays
  shape + (...); default `()`, a history-free law.
- `remap_history(history, old_idx, new_idx)`: carry the pair history across a
  neighbour-list rebuild; default: each value follows its partner, new
  partners start from zero (`jaxrot.contacts.remap_pair_history`).
- `forget(history, mask)`: the history of candidates that are not in contact
  (`mask` False) reset; default zero.
- `time_step_warnings(scene, params)`: messages for a dt within the refusal
  limit that is still unstable or inaccurate for the law; default none.
- `sliding(contacts, params, history) -> S bool`: which contacts slide
  (Coulomb branch), for `jaxrot.calibrate.slip_statistics`; optional.
- `mix(params_a, params_b)`: the parameters of a contact between two species
  from theirs (`jaxrot.materials.table`); default the geometric mean.
- `table_keys()` and `params_from_table(table, mass_i, mass_j)`: the keys of
  a scene file's [contact] table (name -> (domain, default, description)) and
  the `Params` it gives; default: the table holds the parameters by name.

A new law is one module in `jaxrot/laws/` plus one line in the registry of
`jaxrot/laws/__init__.py` (README: "Adding a contact law").
"""

import abc
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxrot.contacts import remap_pair_history

DOMAINS = {
    ">= 0": lambda a: a >= 0,
    "> 0": lambda a: a > 0,
    "in (0, 1]": lambda a: (a > 0) & (a <= 1),
    "any": lambda a: np.ones_like(a, bool),
}


def effective_mass(mass_i, mass_j=math.inf):
    """m_i m_j / (m_i + m_j); a wall (mass_j = inf) gives m_i."""
    mass_i = np.asarray(mass_i, float)
    mass_j = np.asarray(mass_j, float)
    # m_i / (1 + m_i / m_j) is m_i for a wall without an inf / inf
    return mass_i / (1.0 + mass_i / mass_j)


def param(default=dataclasses.MISSING, *, domain=">= 0", doc=""):
    """A parameter field of a law's `Params`: its default, physical domain (a key of DOMAINS) and meaning."""
    if domain not in DOMAINS:
        raise ValueError(f"domain = {domain!r}; choose one of {tuple(DOMAINS)}.")
    return dataclasses.field(default=default, metadata={"domain": domain, "doc": doc})


def _refuse_non_numbers(params):
    # values come in here (also when JAX rebuilds the pytree with tracers or placeholders):
    # refuse only what is certainly not a number, so that a typo fails now, not deep in a run
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if isinstance(value, (str, bytes, bool, np.bool_)) or (
            isinstance(value, np.ndarray) and value.dtype.kind in "USOb"
        ):
            raise ValueError(
                f"{type(params).__name__}.{f.name} = {value!r} is a {type(value).__name__}"
                + (f" of {value.dtype}" if isinstance(value, np.ndarray) else "")
                + "; give a number or an array of numbers (e.g. 0.3)."
            )


def _astype(self, dtype):
    """The same parameters as arrays of `dtype`."""
    return jax.tree_util.tree_map(lambda p: jnp.asarray(p, dtype), self)


def params_dataclass(cls):
    """Make `cls` a law's parameter pytree: a frozen dataclass, every field a leaf, with `astype`.

    Its fields are declared with `param(...)`; a non-number (a string, a bool)
    is refused when the object is made.
    """
    cls.__post_init__ = _refuse_non_numbers
    cls.astype = _astype
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


def is_params(value) -> bool:
    """Whether `value` is a law's parameter pytree (made by `params_dataclass`)."""
    return dataclasses.is_dataclass(value) and not isinstance(value, type) and hasattr(value, "astype")


def param_names(params_or_class):
    """The parameter names of a `Params` class or object, in field order."""
    return tuple(f.name for f in dataclasses.fields(params_or_class))


def param_domain(params_or_class, name):
    """The domain of parameter `name` (a key of DOMAINS)."""
    for f in dataclasses.fields(params_or_class):
        if f.name == name:
            return f.metadata.get("domain", "any")
    raise KeyError(name)


def is_concrete(params) -> bool:
    """True unless some leaf is traced (inside jit, grad or vmap)."""
    return not any(isinstance(p, jax.core.Tracer) for p in jax.tree_util.tree_leaves(params))


class ContactLaw(abc.ABC):
    """The protocol of a contact law (module docstring). Subclasses are frozen dataclasses."""

    Params = None  # the class of the parameter pytree
    friction = True  # whether the law has a tangential force (and so torques)
    # a law whose contacts hold on past touching (JKR's neck, to a pull-off distance): its `touching`
    # says which candidates are in contact, and the scene lists pairs up to 2 max(radius) + skin / 2
    beyond_contact = False

    @abc.abstractmethod
    def block(self, c, params, history, dt):
        """(force, f_t, history) for one block of candidate contacts over a step dt (module docstring)."""

    @abc.abstractmethod
    def contact_duration(self, params, mass_i, mass_j=math.inf, radius_i=None, radius_j=None):
        """Duration [time] of a collision of a sphere of mass_i, radius_i with a sphere (or a wall, mass_j inf)."""

    @abc.abstractmethod
    def elastic_energy(self, c, params, history=()):
        """Elastic energy [energy] stored in each candidate contact, shape S; zero where c.mask is False."""

    def init_history(self, shape, dtype):
        return ()

    def touching(self, c, params, history):
        """Which candidates are in contact, shape S: those that overlap (c.mask), for a law without
        `beyond_contact`; such a law says which others still are (from its history)."""
        return c.mask

    def reach(self, params, radius_eff):
        """How far past touching (-overlap [length]) a contact of effective radius radius_eff can hold on,
        host-side, for `beyond_contact` laws (0 for the others)."""
        return 0.0

    def remap_history(self, history, old_idx, new_idx):
        if not jax.tree_util.tree_leaves(history):
            return history
        return remap_pair_history(history, old_idx, new_idx)

    def forget(self, history, mask):
        def reset(h):
            m = mask.reshape(mask.shape + (1,) * (h.ndim - mask.ndim))
            return jnp.where(m, h, jnp.zeros((), h.dtype))

        return jax.tree_util.tree_map(reset, history)

    def time_step_warnings(self, scene, params):
        return []

    def mix(self, params_a, params_b):
        """The `Params` of a contact between species a and b from theirs (`jaxrot.materials.table`): the
        geometric mean sqrt(p_a p_b) of every parameter, LAMMPS' rule for pair granular."""
        return type(params_a)(**{n: float(np.sqrt(float(getattr(params_a, n)) * float(getattr(params_b, n))))
                                 for n in param_names(params_a)})

    def sliding(self, c, params, history=()):
        raise NotImplementedError(f"{type(self).__name__} does not say which contacts slide.")

    def check_params(self, params):
        """Host-side checks: params is this law's `Params`, every concrete value finite and in its domain.

        Traced values (inside jit or grad) are skipped: they are checked where
        they enter from the host.
        """
        if self.Params is not None and not isinstance(params, self.Params):
            names = ", ".join(f"{n}=..." for n in param_names(self.Params))
            raise ValueError(
                f"params is a {type(params).__name__}; the law {self!r} takes {self.Params.__name__}({names})."
            )
        for f in dataclasses.fields(params):
            value = getattr(params, f.name)
            if isinstance(value, jax.core.Tracer):
                continue
            a = np.asarray(value)
            name = f"{type(params).__name__}.{f.name}"
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} = {value} is not finite; give a finite value.")
            domain = f.metadata.get("domain", "any")
            if not np.all(DOMAINS[domain](a)):
                if domain == ">= 0":
                    raise ValueError(
                        f"{name} = {value} is negative; {f.name} must be >= 0 (a negative value would feed energy "
                        "into contacts)."
                    )
                raise ValueError(f"{name} = {value} is outside its range; {f.name} must be {domain}.")

    @classmethod
    def table_keys(cls):
        """The keys of a scene file's [contact] table: name -> (domain, default or None, description)."""
        out = {}
        for f in dataclasses.fields(cls.Params):
            default = None if f.default is dataclasses.MISSING else f.default
            out[f.name] = (f.metadata.get("domain", "any"), default, f.metadata.get("doc", ""))
        return out

    def params_from_table(self, table, mass_i, mass_j=math.inf):
        """`Params` from a scene file's [contact] table: the parameters by name (mass_i, mass_j: the lightest pair)."""
        names = param_names(self.Params)
        unknown = sorted(set(table) - set(names))
        if unknown:
            raise ValueError(f"unknown key(s) {unknown} for the law {self!r}; its parameters are {list(names)}")
        missing = [f.name for f in dataclasses.fields(self.Params)
                   if f.default is dataclasses.MISSING and table.get(f.name) is None]
        if missing:
            raise ValueError(f"missing key(s) {missing}: the law {type(self).__name__} needs them")
        return self.Params(**{k: v for k, v in table.items() if v is not None})
