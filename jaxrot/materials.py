"""Materials: a law's parameters per pair of species, as (S, S) tables.

With `Scene(species=...)` (an index 0..S-1 per sphere, and `Plane(species=...)`
per wall), each leaf of the law's `Params` is either a scalar, shared by every
contact, or a symmetric (S, S) table whose entry [a, b] acts in a contact of
species a and b. The contacts carry their species (`Contacts.species_i`,
`species_j`), and `per_contact` gathers each table to the contacts' shape
before the law sees it: the law's arithmetic is elementwise, so it runs
unchanged, and every entry is differentiable. A scene without species has
scalar leaves and no gather.

`table(law, per_species, pairs)` builds the tables from one `Params` per
species with the law's mixing rule (`ContactLaw.mix`: the geometric mean of
each parameter, as LAMMPS' pair granular mixes, unless the law says
otherwise), entries given in `pairs` taking precedence.
"""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np


def species_arrays(scene):
    """(species (N,), wall species (W,)) as arrays for the contacts, or (None, None) in a scene without species."""
    if scene.species is None:
        return None, None
    return jnp.asarray(scene.species), jnp.asarray(scene.wall_species)


def per_contact(params, c):
    """`params` with every (S, S) leaf gathered to the contacts' species pairs (shape S of `c`)."""
    if c.species_i is None:
        return params
    # jnp.asarray: a numpy table closed over under jit takes traced species
    return jax.tree_util.tree_map(lambda p: jnp.asarray(p)[c.species_i, c.species_j] if jnp.ndim(p) == 2 else p,
                                  params)


def pair_params(params, a, b):
    """`params` of the contact between species a and b (scalar leaves)."""
    return jax.tree_util.tree_map(lambda p: p[a, b] if np.ndim(p) == 2 else p, params)


def table(law, per_species, pairs=None):
    """The law's `Params` with (S, S) tables from one `Params` per species (S of them, walls' included).

    Entry [a, b] is `pairs[(a, b)]` where given (a <= b), else `law.mix(per_species[a], per_species[b])`
    ([a, a] is per_species[a]). Every leaf becomes an (S, S) array.
    """
    s = len(per_species)
    pairs = dict(pairs or {})
    for (a, b) in pairs:
        if not (0 <= a <= b < s):
            raise ValueError(f"pairs key ({a}, {b}): give (a, b) with 0 <= a <= b < {s} (the number of species).")
    cls = type(per_species[0])
    for k, p in enumerate(per_species):
        if type(p) is not cls:
            raise ValueError(f"per_species[{k}] is a {type(p).__name__}; every species needs a {cls.__name__}.")
    entry = {}
    for a, b in itertools.combinations_with_replacement(range(s), 2):
        entry[a, b] = pairs.get((a, b), per_species[a] if a == b else law.mix(per_species[a], per_species[b]))
    names = [f.name for f in dataclasses.fields(cls)]
    columns = {}
    for name in names:
        t = np.zeros((s, s))
        for (a, b), p in entry.items():
            t[a, b] = t[b, a] = float(getattr(p, name))
        columns[name] = t
    return cls(**columns)


def check_tables(scene, params):
    """Refuse leaves that are neither scalars nor the scene's symmetric (S, S) tables."""
    s = scene.n_species
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        shape = jnp.shape(value)
        where = f"{type(params).__name__}.{f.name}"
        if shape == ():
            continue
        if scene.species is None:
            raise ValueError(f"{where} has shape {shape}: a scene without species takes scalar parameters; give "
                             "Scene(species=...) for (S, S) tables.")
        if shape != (s, s):
            raise ValueError(f"{where} has shape {shape}; give a scalar or an ({s}, {s}) table (the scene's {s} "
                             "species, walls' included).")
        if not isinstance(value, jax.core.Tracer) and not np.array_equal(np.asarray(value), np.asarray(value).T):
            raise ValueError(f"{where} is not symmetric: entry [a, b] and [b, a] act in the same contact.")


def species_pairs(scene):
    """The (a, b) species pairs, a <= b, of the scene's possible contacts (spheres and walls); (0, 0) without
    species."""
    if scene.species is None:
        return [(0, 0)]
    return sorted({(a, b) for a, b, _ in lightest_pairs(scene)}) or [(0, 0)]


def lightest_pairs(scene):
    """[(a, b, (i, j))]: for every kind of contact, the lightest pair of spheres i, j of species a <= b (j None
    for a wall of species b): the shortest contact of that kind."""
    order = np.argsort(scene.mass, kind="stable")
    species = np.zeros(scene.n, np.int32) if scene.species is None else scene.species
    lightest = {}  # species -> its spheres, lightest first
    for i in order:
        lightest.setdefault(int(species[i]), []).append(int(i))
    out = []
    present = sorted(lightest)
    for a, b in itertools.combinations_with_replacement(present, 2):
        if a == b and len(lightest[a]) < 2:
            continue
        i, j = (lightest[a][0], lightest[a][1]) if a == b else (lightest[a][0], lightest[b][0])
        out.append((a, b, (i, j)))
    walls = sorted({w.species for w in scene.walls}) if scene.species is not None else ([0] if scene.walls else [])
    for w in walls:
        for a in present:
            out.append((min(a, w), max(a, w), (lightest[a][0], None)))
    return out
