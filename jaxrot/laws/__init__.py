"""Contact laws: one module each, all registered here by name.

A law is a `ContactLaw` (`jaxrot.laws.base`, which says what a law provides):
a frozen dataclass of static options with a `Params` pytree of its
differentiable parameters, its per-contact history, its contact duration and
time-step warnings, and its elastic energy. The rest of the package asks the
law; nothing else names its parameters. `Scene(law=...)` takes an instance;
scene files name it by its registry key (`[contact] law = "lecture"`).

To add a law: write `jaxrot/laws/<name>.py` with a `ContactLaw` subclass and
its `Params`, and add one line to `REGISTRY` below (README: "Adding a contact
law").
"""

from jaxrot.laws.base import ContactLaw, effective_mass, is_params, param, param_domain, param_names, params_dataclass
from jaxrot.laws.gran import GranHistory, GranParams
from jaxrot.laws.granular import Granular, GranularParams
from jaxrot.laws.lecture import (
    ContactParams, SpringDashpotHaffWerner, contact_duration, haff_werner_tangential, params_from_restitution,
    restitution_params, spring_dashpot_normal,
)
from jaxrot.laws.smooth import SmoothSpringDashpotHaffWerner

# name -> law class; the name is what a scene file's [contact] law = "..." gives
REGISTRY = {
    "lecture": SpringDashpotHaffWerner,
    "lecture_smooth": SmoothSpringDashpotHaffWerner,
    "gran_history": GranHistory,
    "granular": Granular,
}


def from_lammps(text):
    """(law, params) from LAMMPS text, with LAMMPS' meaning of every coefficient: a classic pair_style
    line ("gran/hooke/history kn kt gamman gammat xmu dampflag", `jaxrot.laws.gran.from_lammps`) or a
    `pair_style granular` pair_coeff after the type numbers ("hertz/material E damp nu tangential mindlin
    NULL xt mu ...", `jaxrot.laws.granular.from_lammps`). For several species (`Scene(species=...)`), a
    dict {(i, j): text} (0-based, i <= j) gives params of (S, S) tables, the pairs not given mixed."""
    from jaxrot.laws import gran, granular

    if isinstance(text, dict):
        return _from_lammps_species(text)
    if text.split()[:1] and text.split()[0].startswith("gran/"):
        return gran.from_lammps(text)
    return granular.from_lammps(text)


def _from_lammps_species(texts):
    """(law, params with (S, S) tables) from {(i, j): text}, 0-based species i <= j: the pairs not given
    mixed by the law's rule from (i, i) and (j, j) (`jaxrot.materials.table`), as LAMMPS mixes them."""
    from jaxrot import materials

    for key in texts:
        if not (isinstance(key, tuple) and len(key) == 2 and all(isinstance(k, int) and k >= 0 for k in key)
                and key[0] <= key[1]):
            raise ValueError(f"from_lammps key {key!r}: give (i, j) with 0 <= i <= j, the 0-based species.")
    s = 1 + max(j for _, j in texts)
    made = {key: from_lammps(text) for key, text in texts.items()}
    law = next(iter(made.values()))[0]
    for key, (other, _) in made.items():
        if other != law:
            raise ValueError(f"from_lammps: species {key} have the law {other!r}, species {next(iter(made))} "
                             f"{law!r}; one scene has one law (its coefficients may differ per species pair).")
    missing = [a for a in range(s) if (a, a) not in made]
    if missing:
        raise ValueError(f"from_lammps: species {missing} have no ({missing[0]}, {missing[0]}) entry; every "
                         "species needs its own coefficients (the unlike pairs may be mixed from them).")
    pairs = {key: p for key, (_, p) in made.items() if key[0] != key[1]}
    return law, materials.table(law, [made[a, a][1] for a in range(s)], pairs)


def get(name, **options):
    """The law registered as `name`, made with `options` (its static fields, e.g. friction=False)."""
    if name not in REGISTRY:
        raise ValueError(f"law = {name!r} is not a registered contact law; choose one of {sorted(REGISTRY)}.")
    return REGISTRY[name](**options)


def check_law(law):
    """Refuse an object that is not a contact law, saying what it lacks."""
    if isinstance(law, ContactLaw):
        return law
    needed = ("block", "init_history", "contact_duration", "elastic_energy")
    missing = [m for m in needed if not callable(getattr(law, m, None))]
    raise ValueError(
        f"law = {law!r} is not a contact law: subclass jaxrot.laws.ContactLaw"
        + (f" (it lacks {', '.join(missing)})" if missing else "")
        + "; see jaxrot.laws.base for what a law provides."
    )


__all__ = [
    "REGISTRY", "ContactLaw", "ContactParams", "GranHistory", "GranParams", "Granular", "GranularParams",
    "SmoothSpringDashpotHaffWerner",
    "SpringDashpotHaffWerner", "check_law", "from_lammps", "contact_duration", "effective_mass", "get", "haff_werner_tangential", "is_params", "param",
    "param_domain", "param_names", "params_dataclass", "params_from_restitution", "restitution_params",
    "spring_dashpot_normal",
]
