"""Time-step limits of the lecture's law's explicit contact forces, and a recommended dt.

This is the lecture's law's stability analysis (`jaxrot.laws.lecture`, whose
`time_step_warnings` it gives); another law gives its own. Three time scales
decide dt for the lecture's law:

- the contact duration t_c = pi / omega_d (`jaxrot.laws.contact_duration`),
  which dt must resolve for accuracy;
- the stability limit of the explicit normal spring-dashpot: velocity Verlet
  on m d'' = -k_n d - gamma_n d';
- the stability limit of the explicit viscous friction F_t = -gamma_t v_s: the
  slip v_s relaxes at the rate lambda = gamma_t (1/m_i + R_i^2/I_i + 1/m_j + R_j^2/I_j)
  (the j terms absent for a wall), 7 gamma_t / (2 m) for a solid sphere on a
  wall, 7 gamma_t / m for two equal solid spheres.

Derivation of the limits (one linear contact; x the overlap, u = v(t + dt/2),
a the acceleration, h = dt, omega_0^2 = k_n/m_eff, beta = gamma_n/(2 m_eff)):

  normal, "half_step" (the dashpot sees u):
      u' = (1 - 2 beta h) u - omega_0^2 h x,   x' = x + h u'
    has trace 2 - omega_0^2 h^2 - 2 beta h and determinant 1 - 2 beta h; the
    Jury conditions give omega_0^2 h^2 + 4 beta h < 4, that is
      h < 2 / (beta + sqrt(beta^2 + omega_0^2))   (2/omega_0 undamped).
  normal, "predicted" (the dashpot sees u + h/2 a): a 3x3 map M of
    (x, h u, h^2 a) (`normal_step_matrix`); det(M + 1) = 4 - 8 beta h - omega_0^2 h^2,
    so an eigenvalue crosses -1 at
      h = 2 / (2 beta + sqrt(4 beta^2 + omega_0^2)),
    the damping counting twice (tests/test_stability.py checks this against
    the spectral radius).
  tangential, "half_step": v_s' = (1 - lambda h) v_s, so the slip keeps its
    sign for lambda h < 1 ("monotone") and stays bounded for lambda h < 2
    ("bounded"); beyond, the viscous branch overshoots and only the Coulomb cap
    mu |F_n| bounds the chatter.
  tangential, "predicted": (v_s, h a) -> [[1 - z, -z/2], [-z, -z/2]] with
    z = lambda h; its eigenvalues are bounded for z < 1 and the dominant one is
    positive (no step-to-step sign flip of the slip) for z < 2/3.

Many contacts per sphere raise the fastest rate. With at most `coordination`
= c contacts per sphere, the eigenvalues of the stiffness (or friction)
operator M^-1 sum_contacts k J^T J are at most 2 c max_i(k/m_i) (or
2 c max_i gamma_t (1/m_i + R_i^2/I_i)): |J y|^2 <= 2 (|J_i y_i|^2 + |J_j y_j|^2)
summed over contacts (a Gershgorin-type bound). For one contact (c = 1) the
exact pair rates are used instead.
"""

import math
import warnings

import numpy as np

from jaxrot.laws.lecture import ContactParams, contact_duration, effective_mass
from jaxrot.scene import DAMPING_VELOCITY_CHOICES, MAX_DT_FRACTION
CRITERIA = ("monotone", "bounded")

# Measured by benchmarks/restitution_table.py (benchmarks/results/restitution_table.md): the
# worst relative restitution error, float64, of damped head-on impacts over zeta = 0.1, 0.3, 0.6,
# dt / t_c up to 17% below each entry (five values) and four contact start times, per dt / t_c.
# Both schemes are first order in that worst case (the dashpot's jump at the contact's start and
# end falls between steps); "predicted" has about half the error. The worst is at zeta = 0.6,
# where e ~ 0.1 makes a relative error large.
RESTITUTION_ERROR_TABLE = {
    "half_step": ((0.1, 0.636), (0.05, 0.364), (0.02, 0.142), (0.01, 0.0776), (0.005, 0.0383), (0.002, 0.0135),
                  (0.001, 0.00715)),
    "predicted": ((0.1, 0.359), (0.05, 0.202), (0.02, 0.0634), (0.01, 0.034), (0.005, 0.0154), (0.002, 0.00732),
                  (0.001, 0.00302)),
}
# the largest damping ratio of the table's impacts
TABLE_MAX_ZETA = 0.6


def _choice(value, name, choices):
    if value not in choices:
        raise ValueError(f"{name} = {value!r}; choose one of {choices}.")
    return value


def _positive(value, name, allow_inf=False):
    a = np.asarray(value, float)
    ok = (a > 0) & (np.isfinite(a) | (allow_inf & np.isposinf(a)))
    if a.ndim or not ok:
        want = "> 0 (math.inf for a wall)" if allow_inf else "finite and > 0"
        raise ValueError(f"{name} = {value!r} must be a scalar {want}.")
    return float(a)


def _params(params):
    if not isinstance(params, ContactParams):
        raise ValueError(f"params is a {type(params).__name__}; give jaxrot.ContactParams(k_n=..., ...).")
    values = {}
    for name in ("k_n", "gamma_n", "gamma_t", "mu"):
        a = np.asarray(getattr(params, name), float)
        if a.ndim or not (np.isfinite(a) and a >= 0):
            raise ValueError(f"ContactParams.{name} = {getattr(params, name)!r} must be a finite scalar >= 0.")
        values[name] = float(a)
    return values


def _coordination(c):
    if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 1:
        raise ValueError(f"coordination = {c!r} must be a whole number >= 1 (the most contacts one sphere has).")
    return int(c)


# ---- the normal spring-dashpot -------------------------------------------------


def normal_rates(params: ContactParams, mass_i, mass_j=math.inf):
    """(omega_0, beta) of one contact: omega_0 = sqrt(k_n/m_eff) [1/time], beta = gamma_n/(2 m_eff) [1/time]."""
    p = _params(params)
    m = float(effective_mass(_positive(mass_i, "mass_i"), _positive(mass_j, "mass_j", allow_inf=True)))
    return math.sqrt(p["k_n"] / m), p["gamma_n"] / (2 * m)


def normal_step_matrix(omega_0, beta, dt, damping_velocity="half_step"):
    """One velocity-Verlet step of m d'' = -k d - gamma d' as a linear map, in scaled variables.

    "half_step" acts on (x, dt u) with u = v(t + dt/2); "predicted" on
    (x, dt u, dt^2 a) with a the acceleration of the step before (the dashpot
    sees u + dt/2 a). The scaling leaves the eigenvalues unchanged.
    """
    _choice(damping_velocity, "damping_velocity", DAMPING_VELOCITY_CHOICES)
    w2h2, bh = (omega_0 * dt) ** 2, beta * dt
    if damping_velocity == "half_step":
        # h u' = (1 - 2 b h) h u - w^2 h^2 x;  x' = x + h u'
        return np.array([[1 - w2h2, 1 - 2 * bh], [-w2h2, 1 - 2 * bh]])
    # s' = h^2 a' = -w^2 h^2 x - 2 b h (h u + s/2);  h u' = h u + s';  x' = x + h u'
    s_row = np.array([-w2h2, -2 * bh, -bh])
    hu_row = np.array([0.0, 1.0, 0.0]) + s_row
    x_row = np.array([1.0, 0.0, 0.0]) + hu_row
    return np.stack([x_row, hu_row, s_row])


def spectral_radius(matrix):
    return float(np.max(np.abs(np.linalg.eigvals(matrix))))


def _bisect_limit(unstable, hi):
    """The smallest z in (0, hi] where unstable(z) turns True (z = rate x dt), by bisection."""
    lo = 0.0
    if not unstable(hi):
        return math.inf
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if unstable(mid) else (mid, hi)
        if hi - lo < 1e-13 * hi:
            break
    return 0.5 * (lo + hi)


def normal_dt_limit(params: ContactParams, mass_i, mass_j=math.inf, damping_velocity="half_step", coordination=1):
    """Largest stable dt of the explicit spring-dashpot [time].

    "half_step": 2 / (beta + sqrt(beta^2 + omega_0^2)); "predicted":
    2 / (2 beta + sqrt(4 beta^2 + omega_0^2)) (module docstring).
    With coordination c > 1, omega_0^2 and beta are replaced by their
    many-contact bounds 2 c k_n / min(m) and 2 c gamma_n / (2 min(m)).
    """
    _choice(damping_velocity, "damping_velocity", DAMPING_VELOCITY_CHOICES)
    c = _coordination(coordination)
    omega_0, beta = normal_rates(params, mass_i, mass_j)
    if c > 1:
        p = _params(params)
        m_min = min(_positive(mass_i, "mass_i"), _positive(mass_j, "mass_j", allow_inf=True))
        omega_0, beta = math.sqrt(2 * c * p["k_n"] / m_min), 2 * c * p["gamma_n"] / (2 * m_min)
    if omega_0 == 0 and beta == 0:
        return math.inf
    if damping_velocity == "predicted":
        beta = 2 * beta  # the predicted velocity doubles the damping's reach
    return 2.0 / (beta + math.sqrt(beta**2 + omega_0**2))


def numerical_dt_limit(step_matrix, hi):
    """The smallest dt in (0, hi] where the spectral radius of step_matrix(dt) exceeds 1 (bisection); inf if none."""
    return _bisect_limit(lambda h: spectral_radius(step_matrix(h)) > 1 + 1e-12, hi)


# ---- the viscous tangential force ---------------------------------------------


def _compliance(mass, radius, inertia):
    """1/m + R^2/I [1/mass], the slip velocity gained per unit tangential impulse on one sphere."""
    m = _positive(mass, "mass")
    r = _positive(radius, "radius")
    i = 0.4 * m * r**2 if inertia is None else _positive(inertia, "inertia")
    return 1.0 / m + r**2 / i


def tangential_rate(params: ContactParams, mass_i, radius_i, inertia_i=None, mass_j=math.inf, radius_j=None,
                    inertia_j=None):
    """Relaxation rate lambda of the slip under F_t = -gamma_t v_s [1/time].

    lambda = gamma_t (1/m_i + R_i^2/I_i + 1/m_j + R_j^2/I_j); mass_j = inf (the
    default) is a wall, which contributes nothing. Inertia defaults to a solid
    sphere, 2/5 m R^2, giving 7 gamma_t / (2 m) on a wall.
    """
    p = _params(params)
    c = _compliance(mass_i, radius_i, inertia_i)
    if not math.isinf(_positive(mass_j, "mass_j", allow_inf=True)):
        if radius_j is None:
            raise ValueError("radius_j is required for a sphere-sphere contact (mass_j finite); give the partner's radius.")
        c += _compliance(mass_j, radius_j, inertia_j)
    return p["gamma_t"] * c


def tangential_step_matrix(rate, dt, damping_velocity="half_step"):
    """One step of the sticking slip v_s as a linear map: (v_s,) or (v_s, dt a) for "predicted"."""
    _choice(damping_velocity, "damping_velocity", DAMPING_VELOCITY_CHOICES)
    z = rate * dt
    if damping_velocity == "half_step":
        return np.array([[1.0 - z]])
    return np.array([[1.0 - z, -0.5 * z], [-z, -0.5 * z]])


# z = lambda dt at the limit, by update and criterion (module docstring)
_TANGENTIAL_LIMITS = {
    ("half_step", "monotone"): 1.0,
    ("half_step", "bounded"): 2.0,
    ("predicted", "monotone"): 2.0 / 3.0,
    ("predicted", "bounded"): 1.0,
}


def tangential_dt_limit(params: ContactParams, mass_i, radius_i, inertia_i=None, mass_j=math.inf, radius_j=None,
                        inertia_j=None, damping_velocity="half_step", criterion="monotone", coordination=1):
    """Largest dt for which the explicit viscous friction is well behaved [time].

    criterion "monotone": the slip decays without changing sign from step to
    step (no chatter), lambda dt < 1 ("half_step") or < 2/3 ("predicted");
    "bounded": the viscous branch alone stays bounded, lambda dt < 2 or < 1.
    With coordination c > 1, lambda is replaced by its many-contact bound
    2 c gamma_t max(1/m + R^2/I) over the two spheres.
    """
    _choice(damping_velocity, "damping_velocity", DAMPING_VELOCITY_CHOICES)
    _choice(criterion, "criterion", CRITERIA)
    c = _coordination(coordination)
    rate = tangential_rate(params, mass_i, radius_i, inertia_i, mass_j, radius_j, inertia_j)
    if c > 1:
        p = _params(params)
        per_sphere = [_compliance(mass_i, radius_i, inertia_i)]
        if not math.isinf(float(mass_j)):
            per_sphere.append(_compliance(mass_j, radius_j, inertia_j))
        rate = 2 * c * p["gamma_t"] * max(per_sphere)
    if rate == 0:
        return math.inf
    return _TANGENTIAL_LIMITS[damping_velocity, criterion] / rate


# ---- a whole scene ----------------------------------------------------------


def scene_limits(scene, params: ContactParams, coordination=1):
    """The time scales of `scene` for `params`, a dict of floats [time].

    contact_duration: the shortest t_c (lightest pair, lightest sphere on a wall);
    normal: the normal stability limit of the lightest contact;
    tangential_monotone, tangential_bounded: the friction limits of the contact
    with the fastest slip relaxation (two most compliant spheres, or the most
    compliant one on a wall); each inf where no such contact can occur.
    Uses scene.mass, scene.radius, scene.inertia, scene.walls, scene.damping_velocity.
    """
    p = _params(params)
    mass, radius, inertia = (np.asarray(a, float) for a in (scene.mass, scene.radius, scene.inertia))
    dv = scene.damping_velocity
    compliance = 1.0 / mass + radius**2 / inertia
    by_mass, by_compliance = np.argsort(mass), np.argsort(-compliance)
    # (mass_i, mass_j) of the lightest contacts, (i, j) of the most compliant
    normal_pairs, tangential_pairs = [], []
    if len(mass) >= 2:
        normal_pairs.append((mass[by_mass[0]], mass[by_mass[1]]))
        tangential_pairs.append((by_compliance[0], by_compliance[1]))
    if len(scene.walls):
        normal_pairs.append((mass[by_mass[0]], math.inf))
        tangential_pairs.append((by_compliance[0], None))
    out = dict(contact_duration=math.inf, normal=math.inf, tangential_monotone=math.inf, tangential_bounded=math.inf)
    for m_i, m_j in normal_pairs:
        out["contact_duration"] = min(out["contact_duration"], float(contact_duration(params, m_i, m_j)))
        out["normal"] = min(out["normal"], normal_dt_limit(params, m_i, m_j, dv, coordination))
    if scene.law.friction and p["gamma_t"] > 0:
        for i, j in tangential_pairs:
            partner = {} if j is None else dict(mass_j=mass[j], radius_j=radius[j], inertia_j=inertia[j])
            for criterion in CRITERIA:
                limit = tangential_dt_limit(params, mass[i], radius[i], inertia[i], damping_velocity=dv,
                                            criterion=criterion, coordination=coordination, **partner)
                key = f"tangential_{criterion}"
                out[key] = min(out[key], limit)
    return out


def time_step_warnings(scene, params: ContactParams, coordination=1):
    """Messages (a list of str, empty when all is well) for a dt above a stability limit of `scene`."""
    limits = scene_limits(scene, params, coordination)
    dt = scene.dt
    messages = []
    if dt >= limits["normal"]:
        messages.append(
            f"dt = {dt:g} exceeds the stability limit {limits['normal']:.4g} of the explicit normal spring-dashpot "
            "(2 / (beta + sqrt(beta^2 + omega_0^2)) for the lightest contact): the integration blows up. "
            f"Use dt <= {limits['contact_duration'] / 50:.4g} (t_c/50)."
        )
    if dt >= limits["tangential_monotone"]:
        bounded = dt < limits["tangential_bounded"]
        messages.append(
            f"dt = {dt:g} exceeds {limits['tangential_monotone']:.4g}, the limit of the explicit viscous friction "
            f"(gamma_t (1/m + R^2/I) dt must stay below {_TANGENTIAL_LIMITS[scene.damping_velocity, 'monotone']:g} "
            f"with damping_velocity={scene.damping_velocity!r}): the slip "
            + ("changes sign every step (decaying chatter)" if bounded else
               "chatters with an amplitude that only the Coulomb cap mu |F_n| bounds")
            + f". Reduce dt below {limits['tangential_monotone']:.4g} or gamma_t below "
            f"{float(params.gamma_t) * limits['tangential_monotone'] / dt:.4g}."
        )
    return messages


def restitution_error(fraction, damping_velocity="half_step"):
    """The measured worst relative restitution error at dt = fraction x t_c (RESTITUTION_ERROR_TABLE).

    Log-log interpolation in `RESTITUTION_ERROR_TABLE`; below its finest dt,
    extrapolated with the order of the two finest entries.
    """
    _choice(damping_velocity, "damping_velocity", DAMPING_VELOCITY_CHOICES)
    table = sorted(RESTITUTION_ERROR_TABLE[damping_velocity])
    f, e = np.log(np.array(table)).T
    z = math.log(_positive(fraction, "fraction"))
    if z <= f[0]:
        order = (e[1] - e[0]) / (f[1] - f[0])
        return float(math.exp(e[0] + order * (z - f[0])))
    return float(math.exp(np.interp(z, f, e)))


def recommend_dt(params: ContactParams, mass_i, mass_j=math.inf, target="1%", radius_i=None, radius_j=None,
                 inertia_i=None, inertia_j=None, damping_velocity="predicted"):
    """A dt for a relative restitution error of about `target` [time].

    The largest dt = f t_c, f <= MAX_DT_FRACTION, whose measured error
    (`restitution_error`, worst case over damping ratios) is at most
    `target`; then lowered, if needed, to half the normal stability limit
    and, given radius_i (and radius_j for a pair), to 0.9 of the "monotone"
    friction limit.

    Args:
      target: relative error of the restitution, a float in (0, 1) or a
        string such as "1%".
    """
    if isinstance(target, str):
        text = target.strip()
        try:
            target = float(text[:-1]) / 100 if text.endswith("%") else float(text)
        except ValueError:
            raise ValueError(f"target = {text!r}; give a fraction such as 0.01 or a percentage such as '1%'.") from None
    if isinstance(target, bool) or not (isinstance(target, (int, float, np.floating)) and 0 < target < 1):
        raise ValueError(f"target = {target!r} must be a relative error in (0, 1), e.g. 0.01 or '1%'.")
    _choice(damping_velocity, "damping_velocity", DAMPING_VELOCITY_CHOICES)
    t_c = float(contact_duration(params, _positive(mass_i, "mass_i"), _positive(mass_j, "mass_j", allow_inf=True)))
    if not math.isfinite(t_c):
        raise ValueError("params.k_n = 0: there is no contact duration to resolve; give k_n > 0.")
    m_eff = float(effective_mass(_positive(mass_i, "mass_i"), _positive(mass_j, "mass_j", allow_inf=True)))
    zeta = float(params.gamma_n) / (2 * math.sqrt(float(params.k_n) * m_eff))
    if zeta > TABLE_MAX_ZETA:
        warnings.warn(
            f"the damping ratio zeta = {zeta:.3g} exceeds {TABLE_MAX_ZETA}, the largest the error table was measured "
            "at (the error grows with zeta): the recommended dt may give a larger error than the target; check it "
            "with a simulated impact (benchmarks/restitution_table.py).", RuntimeWarning, stacklevel=2)
    if restitution_error(MAX_DT_FRACTION, damping_velocity) <= target:
        fraction = MAX_DT_FRACTION
    else:  # the error grows with dt: bisect in log(fraction)
        lo, hi = math.log(1e-9), math.log(MAX_DT_FRACTION)
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if restitution_error(math.exp(mid), damping_velocity) <= target else (lo, mid)
        fraction = math.exp(lo)
    dt = fraction * t_c
    dt = min(dt, 0.5 * normal_dt_limit(params, mass_i, mass_j, damping_velocity))
    if radius_i is not None:
        limit = tangential_dt_limit(params, mass_i, radius_i, inertia_i, mass_j, radius_j, inertia_j,
                                    damping_velocity=damping_velocity, criterion="monotone")
        dt = min(dt, 0.9 * limit)
    return dt
