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
    NULL xt mu ...", `jaxrot.laws.granular.from_lammps`)."""
    from jaxrot.laws import gran, granular

    if text.split()[:1] and text.split()[0].startswith("gran/"):
        return gran.from_lammps(text)
    return granular.from_lammps(text)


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
