"""Sensitivities of ensemble means in chaotic scenes: how far a gradient can be trusted, and estimators past that.

A granular flow is chaotic: a perturbation of one sphere's velocity grows
exponentially, collision after collision. The reverse-mode gradient of an
observable of one trajectory's final state is exact for that trajectory, but
it grows like exp(Lyapunov exponent x time) and changes sign from member to
member; past a few collisions per sphere (about 800 steps in the 216-sphere
cooling gas of benchmarks/results/sensitivity.md) the per-member gradients are noise around the quantity one wants, the derivative of the *ensemble mean*
<O(s_n)> with respect to the contact parameters. This module measures where
that happens and estimates the ensemble mean's gradient beyond it.

Inputs everywhere:

- `states`: a batched `State` of B >= 2 members (`jaxrot.ensemble.stack_states`):
  draws of the initial conditions. They are held fixed when params change;
  their t = 0 forces are not: every run starts from the forces of the
  parameters it runs at (`jaxrot.initial.with_forces`, as `scene.init` would
  have computed them), and the gradients include that dependence (members
  that start in contact, a pile, feel it in the first half kick).
- `params`: the scene's law's parameters (`scene.law.Params`, e.g. `jaxrot.ContactParams` for
  the lecture's law, `GranularParams` for `pair granular`'s) with scalar leaves, shared by all
  members.
- `observable(state) -> scalar`: a function of one member's state, e.g.
  `lambda s: jaxrot.energy(scene, s)["kinetic"] / scene.n`, or a vector of q
  such values (`sensitivity` and `ensemble_mean` then give a q-vector per
  leaf and step, for the cost of one); with the estimate at every window
  boundary (every link end) that is a time series of each. Pass the same
  function object again to reuse the compiled code.
- `window`: W steps. Every computation runs the members W steps at a time
  (one compiled program of W steps, whatever the horizon); `n_steps` must be
  a multiple of W.

Functions:

- `sensitivity(scene, states, params, n_steps, observable, method=...)`: the
  ensemble mean <O(s_n)>, its standard error, and an estimate of
  d<O(s_n)>/dparams with a standard error (`SensitivityResult`). Methods:

  "ad": the per-member reverse-mode gradients (through all n steps, chained
    window by window, storing one state per window), averaged. Unbiased for
    the derivative of the ensemble mean of the finite ensemble; its standard
    error is the members' spread / sqrt(B), which grows exponentially with
    n. Use it below the gradient horizon (`gradient_horizon`).
  "windowed": exact reverse mode over short spans, chained through a few
    slow variables Y (by default the translational and rotational kinetic
    energy per sphere, `energy_slow_variables`). The run is cut into links
    (`links`: by default each window of W steps; or L windows each, or links
    that lengthen). The parameters' effect born in link j (its source) is
    followed exactly, by reverse mode, until it is A links old (`age`); then
    only its projection onto Y is kept: the state perturbation is replaced by
    the rescaling of the velocities (and of the spins) that changes the
    ensemble means of Y as much, and that rescaling is carried on link by
    link. With ensemble means over members (bars), s_k the states at the
    k-th link boundary, G_j^a = d<f(s_{j+a})>/dp from the sources in link j
    only (f = (Y, O)), H_k = d<f(s_{k+1})>/dlam for the lift lam of s_k and
    L_k = d<Y(lift(s_k, lam))>/dlam:
        D_n = H_{n-1} L_{n-1}^{-1} S_{n-1} + sum_{a=1}^{min(A, n)} G_{n-a}^a,
        S_n = (H_{n-1} L_{n-1}^{-1} S_{n-1} + G_{n-A}^A)[Y],   S_0 = 0,
    and the estimate is D_n[O]. Every factor is an ensemble mean over at
    most A links, so the variance stays that of an A-link gradient however
    long the run; A at least the number of links is "ad". Why the age: a
    perturbation just born sits on the spheres that just collided (their
    tangential velocities and spins), not spread over the gas as a rescaling
    is. Measured on the 216-sphere cooling gas of
    benchmarks/results/sensitivity.md (32 members, links of 100 steps,
    against a 1024-member finite-difference reference with a 1-2.5 % standard
    error, every 100 steps to 4000): projected at once (A = 1) the chain
    overstated d<KE>/dmu by up to 17 %, growing with the run; A = 2 stayed
    within -1..+8 %, A = 3 (the default) within -2..+7 % and +1 % at 4000
    steps, for 1.4 times A = 2's cost (standard errors 2-6 %); run on to 20000
    steps (benchmarks/results/sensitivity_20000.md, a 256-member reference) A = 3
    stays within -7..+9 % to 10000 steps and drifts to -13..-19 % at 16000-20000.
    Links that lengthen as the gas cools did worse
    (-13..-28 % at 4000 steps). Richer slow variables (the fourth moments of
    the velocities and spins) or a start from a molten, spinning gas did not
    remove A = 1's bias (tried while building this; not in the benchmark).
    Bias left: (1) whatever part of an aged perturbation Y does not capture
    but would still change <O> (give A links at least about one collision
    time per sphere); (2) the mean-field closure
    (one lift for all members); (3) each window's start forces are taken as
    given (the first half kick of a window does not see params: about
    1/(2W) of a window's direct term).
    Cost: A reverse passes over each link (each link end's cotangents pulled
    back A links give the sources of those A links), plus the forward run:
    11 (A = 2) and 15 (A = 3) forward runs of the same members there.
    Memory: the run streams, keeping the states of the last A links (a
    state is about 1 kB per sphere in float64), and one window's steps per
    reverse pass; "ad" keeps a state per window of the whole run.
    Standard error: jackknife over members (the estimate is a smooth
    function of member means). Use it past the gradient horizon; check it
    against "ad" below the horizon and against "fd" at the horizon you need.
  "fd": the central finite difference of the ensemble mean with common random
    numbers (the same members at p +- h for each leaf in `wrt`). Bias
    O(h^2) (curvature of <O>); variance Var(O(p+h) - O(p-h)) / (4 h^2 B):
    below the gradient horizon the pairs stay correlated and it is that of
    the per-member derivative; past it they decorrelate,
    Var(O(p+h) - O(p-h)) -> 2 Var(O), and the standard error approaches
    std(O) / (h sqrt(2 B)): a larger h trades variance for bias. Cost: 2
    forward runs per leaf. The gradient-free baseline, and the reference.

- `gradient_horizon(scene, states, params, n_steps, observable, ...)`: the
  diagnostic: at horizons of window, 2 window, 4 window, ... steps (or those
  given), the per-member reverse-mode gradients' mean, spread and standard
  error against the central finite difference of the ensemble mean, and the
  longest horizon at which the averaged gradient is still usable
  (`GradientHorizon`).
- `ensemble_mean(scene, states, params, n_steps, observable, window)`: the
  ensemble mean <O> and its standard error at every window boundary (the
  forward run alone; what `jaxrot.calibrate.fit_ensemble_mean` fits), and
  `member_values(...)`: each member's O there (whose covariance gives the
  fit's standard errors).

Everything differentiates with respect to all the law's parameter leaves in
reverse mode (their cotangents cost nothing more); "fd" computes the leaves
named in `wrt`. The names come from the law's `Params` class
(`jaxrot.laws.base.param_names`); this module names none.
"""

import dataclasses
import math
import time
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

import jaxrot
from jaxrot import ensemble
from jaxrot.initial import with_forces
from jaxrot.laws.base import DOMAINS, is_params, param_domain, param_names

METHODS = ("ad", "windowed", "fd")


# ---- slow variables --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SlowVariables:
    """Low-dimensional variables that carry a perturbation across windows (the "windowed" method).

    Attributes:
      names: one name per variable, m of them.
      measure: measure(state) -> (m,) array, the variables of one member's state.
      lift: lift(state, lam) -> state, a state changed along the variables by
        lam (m,); lift(state, 0) must be state. It should stay a typical
        state of the flow (e.g. rescaled velocities of a homogeneous gas).
    """

    names: tuple
    measure: Callable
    lift: Callable


def energy_slow_variables(scene):
    """The default slow variables of a gas: translational and rotational kinetic energy per sphere.

    Y = (sum m v^2 / 2N, sum I omega^2 / 2N) [energy], N the spheres taking part (a pool's active
    ones, `jaxrot.pool`); the lift rescales every
    velocity by (1 + lam_0) and every angular velocity by (1 + lam_1), so
    dY/dlam = diag(2 Y) at lam = 0. A homogeneous cooling gas keeps the shape
    of its velocity distribution while it cools, so a rescaled state is a
    typical state of a slightly hotter or colder gas. They do not suit a
    packing that comes to rest (Y -> 0, and what the parameters changed is in
    its positions): there follow every source exactly (`age` = the number of
    links, i.e. "ad") while that is below the gradient horizon, or pass
    slow variables of the packing.
    """
    mass = np.asarray(scene.mass, float)[:, None]
    inertia = np.asarray(scene.inertia, float)[:, None]
    n = scene.n

    def measure(state):
        dtype = state.v.dtype
        # per sphere taking part (a pool's waiting spheres are at rest)
        count = n if state.pool is None else jnp.maximum(jnp.sum(state.pool.active), 1).astype(dtype)
        trans = 0.5 * jnp.sum(jnp.asarray(mass, dtype) * state.v**2) / count
        rot = 0.5 * jnp.sum(jnp.asarray(inertia, dtype) * state.omega**2) / count
        return jnp.stack([trans, rot])

    def lift(state, lam):
        return state.replace(v=state.v * (1 + lam[0]), omega=state.omega * (1 + lam[1]))

    return SlowVariables(("translational", "rotational"), measure, lift)


# ---- results -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SensitivityResult:
    """What `sensitivity` returns.

    Attributes:
      method: "ad", "windowed" or "fd".
      n_steps, window, members: the horizon [steps], the window W [steps], B.
      value: the ensemble mean <O(s_n)> of the B members; value_se its standard error (floats, or
        (q,) arrays for an observable of q values).
      gradient: the params' type (e.g. ContactParams) of floats ((q,) arrays for q observables),
        the estimate of d<O(s_n)>/dparams (for "fd", NaN for leaves not in `wrt`).
      gradient_se: the same type, its standard error (the members' spread / sqrt(B)
        for "ad" and "fd", the jackknife over members for "windowed").
      per_member: for "ad" and "fd", the params' type of (B,) (or (B, q)) arrays, each member's
        gradient (for "fd", its paired difference quotient); None for "windowed".
      steps: (K,) the window boundaries W, 2W, ..., n [steps] (for "windowed", the links' ends).
      gradient_at_steps, gradient_se_at_steps: dict leaf name -> (K,) (or (K, q)), the
        estimate at every one of `steps` ("windowed" and "fd" get them from
        the same run; "ad" only at n, so NaN before).
      seconds: wall time of the call [s] (compilation included on first use).
    """

    method: str
    n_steps: int
    window: int
    members: int
    value: float
    value_se: float
    gradient: Any
    gradient_se: Any
    per_member: Any
    steps: np.ndarray
    gradient_at_steps: dict
    gradient_se_at_steps: dict
    seconds: float = float("nan")

    def __str__(self):
        def fmt(a, digits):
            a = np.atleast_1d(a)
            text = ", ".join(f"{x:.{digits}g}" for x in a)
            return text if a.size == 1 else f"[{text}]"

        leaves = ", ".join(
            f"{k} {fmt(getattr(self.gradient, k), 5)} +- {fmt(getattr(self.gradient_se, k), 2)}"
            for k in param_names(self.gradient) if np.all(np.isfinite(getattr(self.gradient, k)))
        )
        return (f"{self.method}: <O> = {fmt(self.value, 6)} +- {fmt(self.value_se, 2)} after {self.n_steps} steps "
                f"({self.members} members, window {self.window}); d<O>/d: {leaves}")


@dataclasses.dataclass(frozen=True)
class GradientHorizon:
    """What `gradient_horizon` returns: per horizon (rows), for the leaf `wrt`.

    Attributes:
      wrt: the parameter leaf; members: B; fd_step: the finite difference's
        step h [units of the leaf].
      steps: (H,) horizons [steps].
      ad_mean, ad_std, ad_se: (H,) the mean of the members' reverse-mode
        gradients, their spread (sample standard deviation) and the mean's
        standard error ad_std / sqrt(B).
      fd, fd_se: (H,) the central finite difference of the ensemble mean
        (common random numbers) and its standard error.
      value: (H,) the ensemble mean <O> at each horizon.
      horizon: the longest horizon [steps] up to which, at every horizon, the
        averaged gradient is usable: its standard error at most
        `spread_factor` times the finite difference's (the same members, so
        the members' natural spread is in both; what AD adds is the chaos),
        and it agrees with fd within 2 combined standard errors. 0 if none is.
    """

    wrt: str
    members: int
    fd_step: float
    steps: np.ndarray
    ad_mean: np.ndarray
    ad_std: np.ndarray
    ad_se: np.ndarray
    fd: np.ndarray
    fd_se: np.ndarray
    value: np.ndarray
    horizon: int
    spread_factor: float

    def table(self):
        """The rows as a markdown table."""
        lines = [f"| steps | <O> | mean AD d<O>/d{self.wrt} | member spread | SE of mean | FD of <O> | FD SE | spread/abs(FD) |",
                 "|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for i, n in enumerate(self.steps):
            lines.append(
                f"| {n} | {self.value[i]:.5g} | {self.ad_mean[i]:.4g} | {self.ad_std[i]:.3g} | {self.ad_se[i]:.3g} | "
                f"{self.fd[i]:.4g} | {self.fd_se[i]:.2g} | {self.ad_std[i] / abs(self.fd[i]):.3g} |"
            )
        return "\n".join(lines)

    def __str__(self):
        return (f"gradient horizon for d<O>/d{self.wrt} with {self.members} members: {self.horizon} steps\n"
                + self.table())


# ---- host-side checks --------------------------------------------------------------------------


def _whole(n, name, minimum):
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < minimum:
        raise ValueError(f"{name} = {n!r}; give a whole number >= {minimum}.")
    return int(n)


def _check_inputs(scene, states, params, n_steps, window, observable, vector=True):
    """(B, n_steps, window, q): q the observable's length, None for a scalar (vector=False: scalars only)."""
    if not isinstance(states, jaxrot.State):
        raise ValueError(
            f"states is a {type(states).__name__}; give a batched State, "
            "jaxrot.ensemble.stack_states(scene, [scene.init(...), ...])."
        )
    if states.x.ndim != 3 or states.x.shape[1:] != (scene.n, 3):
        raise ValueError(
            f"states.x has shape {states.x.shape}; this scene of {scene.n} spheres needs a batch of members, "
            f"(B, {scene.n}, 3): stack member states with jaxrot.ensemble.stack_states(scene, [...])."
        )
    b = states.x.shape[0]
    if b < 2:
        raise ValueError(f"states hold {b} member; give at least 2 (the standard errors come from the spread).")
    flags = np.asarray(states.error) & jaxrot.errors.FATAL
    if np.any(flags):
        i = int(np.flatnonzero(flags)[0])
        raise ValueError(f"member {i} carries error flags ({jaxrot.errors.describe(int(flags[i]))}); "
                         "start from good states.")
    law_params = scene.law.Params
    if not (is_params(params) and isinstance(params, law_params)):
        raise ValueError(
            f"params is a {type(params).__name__}; this scene's law {type(scene.law).__name__} takes "
            f"{law_params.__name__}({', '.join(f'{k}=...' for k in param_names(law_params))})."
        )
    for name in param_names(params):
        shape = np.shape(getattr(params, name))
        if shape:
            raise ValueError(
                f"params.{name} has shape {shape}; give scalars: the sensitivity is that of the ensemble "
                "mean to parameters shared by all members."
            )
    scene.check_params(params)
    window = _whole(window, "window", 1)
    n_steps = _whole(n_steps, "n_steps", 1)
    if n_steps % window:
        raise ValueError(
            f"n_steps = {n_steps} is not a multiple of window = {window}; use e.g. n_steps = "
            f"{max(window, n_steps - n_steps % window)} or a window that divides {n_steps}."
        )
    if not callable(observable):
        raise ValueError(f"observable is a {type(observable).__name__}; give a function state -> scalar.")
    out = jax.eval_shape(observable, ensemble.member(states, 0))
    shape = getattr(out, "shape", None)
    if shape is None or len(shape) > 1 or shape == (0,) or (vector is False and shape != ()):
        wanted = "a scalar" if vector is False else "a scalar or a vector (q,) of several observables"
        raise ValueError(
            f"observable returned {getattr(out, 'shape', type(out).__name__)} for one member's state; it must "
            f"return {wanted} (e.g. jaxrot.energy(scene, state)['kinetic'] / scene.n)."
        )
    return b, n_steps, window, (shape[0] if shape else None)


def _check_wrt(wrt, params):
    every = param_names(params)
    if wrt is None:
        return every
    try:
        names = (wrt,) if isinstance(wrt, str) else tuple(wrt)
    except TypeError:
        raise ValueError(f"wrt = {wrt!r}; give a field name or a sequence of them, among {every}.") from None
    for name in names:
        if name not in every:
            raise ValueError(f"wrt names {name!r}; choose among {every} (the fields of {type(params).__name__}).")
    if not names:
        raise ValueError(f"wrt is empty; name at least one of {every}.")
    return names


def _check_fd_step(fd_step):
    if isinstance(fd_step, bool) or not isinstance(fd_step, (int, float, np.floating)) or not (
        0 < fd_step < 1 and math.isfinite(fd_step)
    ):
        raise ValueError(
            f"fd_step = {fd_step!r}; give the relative finite-difference step h / |p| in (0, 1), "
            "e.g. 1e-5 for a short, smooth horizon, 0.05 across many collisions."
        )
    return float(fd_step)


def _check_links(links, n_steps, window):
    """The chain's boundaries in windows, [0, ..., n_steps / window], from an int or a sequence of steps."""
    n_windows = n_steps // window
    if isinstance(links, (int, np.integer)) and not isinstance(links, (bool, np.bool_)):
        if links < 1 or n_windows % links:
            raise ValueError(
                f"links = {links!r}: give a whole number of windows per link that divides the "
                f"{n_windows} windows of {window} steps, or the links' end steps as a sequence."
            )
        return list(range(0, n_windows + 1, int(links)))
    try:
        ends = [int(e) for e in links]
        if any(e != f for e, f in zip(ends, links)):  # 200.5 is not a step
            raise ValueError
    except (TypeError, ValueError):
        raise ValueError(f"links = {links!r}; give an int (windows per link) or a sequence of end steps.") from None
    if (not ends or ends[-1] != n_steps or any(e % window for e in ends)
            or any(b <= a for a, b in zip([0] + ends, ends))):
        raise ValueError(
            f"links = {links!r}: the end steps must increase, be multiples of window = {window} and end at "
            f"n_steps = {n_steps}, e.g. {[window * k for k in (1, 3, n_windows)] if n_windows > 3 else [n_steps]}."
        )
    return [0] + [e // window for e in ends]


def _fd_steps(params, names, fd_step):
    """Absolute steps h per leaf: fd_step * |p| (fd_step itself for a leaf at zero); p +- h must stay
    in the leaf's domain (a leaf at 0 with domain >= 0, e.g. mu = 0, has no central difference)."""
    h = {k: fd_step * (abs(float(getattr(params, k))) or 1.0) for k in names}
    for k in names:
        domain = param_domain(params, k)
        p = float(getattr(params, k))
        if not all(bool(DOMAINS[domain](np.asarray(p + s * h[k]))) for s in (-1, 1)):
            raise ValueError(
                f"the central difference in {k} = {p:g} steps to {p - h[k]:g} and {p + h[k]:g}, outside its domain "
                f"({k} {domain}); differentiate at a value inside it, with a smaller fd_step, or use method='ad'.")
    return h


def _raise_on_flags(states, steps, dt=None, first=0):
    """Raise `jaxrot.SimulationError` for the first member whose state carries a fatal flag (members
    numbered from `first`: a group's place in the ensemble)."""
    flags = np.asarray(states.error) & jaxrot.errors.FATAL
    if np.any(flags):
        i = int(np.flatnonzero(flags)[0])
        err = jaxrot.SimulationError(int(flags[i]), ensemble.member(states, i), dt=dt, frozen=True)
        err.args = (f"ensemble member {first + i} raised a flag within the first {steps} steps: {err.args[0]} Its gradient "
                    "would be wrong; give the members more neighbour-list head-room "
                    "(stack_states(..., extra_capacity=...)) or a smaller dt, or start them apart.",)
        raise err


# ---- compiled pieces ---------------------------------------------------------------------------

_CACHE = {}
_CACHE_SIZE = 16


def _cached(key, build):
    """A compiled function per key; keys hold the objects they name (a scene, a function), so ids stay unique."""
    if key not in _CACHE:
        if len(_CACHE) >= _CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = build()
    return _CACHE[key][1]


def _is_float(a):
    return jnp.issubdtype(jnp.result_type(a), jnp.inexact)


def _split(tree):
    """(float leaves, other leaves, treedef) of a pytree: derivatives flow through the float leaves only."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    floats = [a for a in leaves if _is_float(a)]
    others = [a for a in leaves if not _is_float(a)]
    return floats, others, treedef


def _join(floats, others, treedef, template_mask):
    floats, others = iter(floats), iter(others)
    return jax.tree_util.tree_unflatten(treedef, [next(floats) if f else next(others) for f in template_mask])


def _mask(tree):
    return [_is_float(a) for a in jax.tree_util.tree_leaves(tree)]


def _params_array(params, dtype):
    """The leaves of a law's parameters, in field order, as one (P,) array."""
    return jnp.stack([jnp.asarray(getattr(params, k), dtype) for k in param_names(params)])


def _params_of(array, cls):
    """The law's parameters (class `cls`) from a (P,) array in field order; any leading axes stay."""
    return cls(**{k: array[..., i] for i, k in enumerate(param_names(cls))})


def _group(b, group_size):
    return ensemble.default_group_size(b) if group_size is None else _whole(group_size, "group_size", 1)


def _map(f, xs, group):
    """f over the `group` members of xs: the one member alone (group 1, the CPU default), else vmapped."""
    if group == 1:
        out = f(jax.tree_util.tree_map(lambda a: a[0], xs))
        return jax.tree_util.tree_map(lambda a: a[None], out)
    return jax.vmap(f)(xs)


def _window(scene, state, params, window, fresh, checkpoint=None):
    """W steps of one member. fresh (a bool scalar, true for the run's first window): start from the
    forces of `params` (`with_forces`), not those stored by `scene.init` for its own parameters."""
    state = jax.lax.cond(fresh, lambda s: with_forces(scene, s, params), lambda s: s, state)
    return jaxrot.rollout(scene, state, params, window, checkpoint=checkpoint)


def _advance_fn(scene, window, group, cls):
    """advance(states, p (G, P), fresh) -> the G members' states after W steps (p: each member's
    parameters, the P fields of the law's parameter class `cls`; fresh: as for `_window`)."""

    def build():
        def advance(states, p, fresh):
            return _map(lambda args: _window(scene, args[0], _params_of(args[1], cls), window, fresh),
                        (states, p), group)

        return (scene, jax.jit(advance))

    return _cached(("advance", id(scene), window, group, cls), build)


def _pullback_fn(scene, window, group, checkpoint, cls):
    """pullback(states, p (G, P), cts, fresh) -> (cotangents at the start states, cotangents of p), for a
    group of G.

    cts: the float leaves of a batched state with an extra axis C after the
    member axis, (G, C, ...): C cotangents at the end of the window per member.
    Returns them pulled back through the W steps (recomputed forward, then
    reverse mode): the start states' float leaves (G, C, ...) and the
    parameters (G, C, P). fresh: as for `_window`.
    """

    def build():
        def pullback(states, p, cts, fresh):
            def one(args):
                state, p, cts = args
                floats, others, treedef = _split(state)
                mask = _mask(state)

                def run(fl, p):
                    out = _window(scene, _join(fl, others, treedef, mask), _params_of(p, cls), window, fresh,
                                  checkpoint)
                    out_floats, out_others, _ = _split(out)
                    return out_floats, out_others

                _, vjp, _ = jax.vjp(run, floats, p, has_aux=True)
                ct_floats, ct_p = jax.vmap(vjp)(cts)
                return ct_floats, ct_p

            return _map(one, (states, p, cts), group)

        return (scene, jax.jit(pullback))

    return _cached(("pullback", id(scene), window, group, checkpoint, cls), build)


def _measure_fn(scene, observable, slow):
    """measure(states) -> (f (G, C), cts (G, C, ...), L (G, m, m)) for a group of G members: f = (Y_1..Y_m, O),
    its gradients with respect to the state's float leaves, and L = dY(lift(s, lam))/dlam at lam = 0."""

    def build():
        def f(state):
            return jnp.concatenate([slow.measure(state), jnp.reshape(observable(state), (-1,))])

        def one(state):
            floats, others, treedef = _split(state)
            mask = _mask(state)
            g = lambda fl: f(_join(fl, others, treedef, mask))  # noqa: E731
            value, vjp = jax.vjp(g, floats)
            (cts,) = jax.vmap(vjp)(jnp.eye(value.shape[0], dtype=value.dtype))
            m = len(slow.names)
            lam0 = jnp.zeros(m, state.v.dtype)
            lift_jac = jax.jacfwd(lambda lam: slow.measure(slow.lift(state, lam)))(lam0)
            return value, cts, lift_jac

        return ((scene, observable, slow), jax.jit(jax.vmap(one)))

    return _cached(("measure", id(scene), id(observable), id(slow)), build)


def _lift_fn(scene, slow):
    """lift_pull(states, ct floats (G, C, ...)) -> (G, C, m): the cotangents at the start states pulled
    back through lift(s, lam) at lam = 0: d f_end / d lam."""

    def build():
        def one(state, cts):
            floats, others, treedef = _split(state)
            mask = _mask(state)
            m = len(slow.names)

            def lifted(lam):
                return _split(slow.lift(_join(floats, others, treedef, mask), lam))[0]

            _, vjp = jax.vjp(lifted, jnp.zeros(m, state.v.dtype))
            return jax.vmap(lambda ct: vjp(ct)[0])(cts)

        return ((scene, slow), jax.jit(jax.vmap(one)))

    return _cached(("lift", id(scene), id(slow)), build)


# ---- the sweeps --------------------------------------------------------------------------------


class _Runner:
    """The members of one ensemble advanced and differentiated window by window.

    The members run in groups of `group` (a host loop over groups; within a
    group vmapped, or one member at a time for a group of 1), so the compiled
    programs have the group's shape: any number of members reuses them.
    """

    def __init__(self, scene, states, params, window, observable, slow, group_size, checkpoint):
        self.scene, self.window = scene, window
        self.b = states.x.shape[0]
        self.dtype = states.x.dtype
        self.group = _group(self.b, group_size)
        if self.b % self.group:
            raise ValueError(
                f"group_size = {self.group} does not divide the {self.b} members; use a divisor of {self.b} "
                "or None for the default."
            )
        if slow is None:
            slow = _cached(("slow", id(scene)), lambda: (scene, energy_slow_variables(scene)))
        if not isinstance(slow, SlowVariables):
            raise ValueError(f"slow is a {type(slow).__name__}; give a SlowVariables (or None for the energies).")
        self.slow, self.m = slow, len(slow.names)
        g = self.group
        self.states = [jax.tree_util.tree_map(lambda a: a[i:i + g], states) for i in range(0, self.b, g)]
        self.cls, self.names = type(params), param_names(params)
        self.p = _params_array(params, self.dtype)
        self._advance = _advance_fn(scene, window, g, self.cls)
        self._pullback = _pullback_fn(scene, window, g, checkpoint, self.cls)
        self._measure = _measure_fn(scene, observable, slow)
        self._lift = _lift_fn(scene, slow)

    # window k = 0, the run's first, starts from the forces of the run's parameters p
    def advance(self, group, p, k):
        """A group's states after window k."""
        return self._advance(group, p, jnp.asarray(k == 0))

    def pullback(self, group, p, cts, k):
        """Cotangents at the start of window k and of p (`_pullback_fn`)."""
        return self._pullback(group, p, cts, jnp.asarray(k == 0))

    def group_params(self, p):
        return jnp.broadcast_to(jnp.asarray(p, self.dtype), (self.group, len(self.names)))

    def measure(self, groups, which=0):
        """f (B, C), its state gradients (per group) or the lift Jacobians (B, m, m) of the members."""
        out = [self._measure(s)[which] for s in groups]
        return out if which == 1 else np.concatenate([np.asarray(o) for o in out])

    def trajectory(self, n_windows, p=None, keep_states=True):
        """Forward: the states at every window boundary (if keep_states) and f at each, (K+1, B, C)."""
        p = self.group_params(self.p if p is None else p)
        s = self.states
        kept, values = [s], [self.measure(s)]
        for k in range(n_windows):
            s = [self.advance(group, p, k) for group in s]
            if keep_states:
                kept.append(s)
            values.append(self.measure(s))
        for g, group in enumerate(s):
            _raise_on_flags(group, n_windows * self.window, self.scene.dt, g * self.group)
        return kept, np.stack(values)

    def ad(self, kept, n_windows):
        """Per-member reverse-mode gradients of f(s_n), n = n_windows W, w.r.t. p: (B, C, P)."""
        p = self.group_params(self.p)
        grads = []
        for i in range(len(self.states)):
            (cts,) = self.measure([kept[n_windows][i]], which=1)
            grad = 0.0
            for k in range(n_windows - 1, -1, -1):
                cts, ct_p = self.pullback(kept[k][i], p, cts, k)
                grad = grad + np.asarray(ct_p)
            grads.append(grad)
        return np.concatenate(grads)

    def aged_jacobians(self, boundaries, age):
        """The forward run and, per link end e = 1..K (links between the window boundaries
        `boundaries`, K + 1 of them) and member, with the A = `age` links before it:
        G (K, A, B, C, P): G[e-1, a-1] = df(s_e)/dp from the sources in link e - a only (zero
        where e - a < 0), one reverse pass from s_e back through a links; H (K, B, C, m) = df(s_e)/dlam,
        lam lifting s_{e-1}; L (K, B, m, m) = dY(lift(s_{e-1}))/dlam (s_e: the states at boundaries[e]).

        Streams: the members run forward link by link, and only the states a later pullback still
        needs (those of the last A links) are kept, so the memory is about A links' windows of
        states per member, whatever the horizon. Returns (f at every window boundary (n/W + 1, B, C),
        (G, H, L)).
        """
        p = self.group_params(self.p)
        n_params = self.p.shape[0]
        s = self.states
        kept, values = {0: s}, [self.measure(s)]
        gs, hs, ls = [], [], []
        for e in range(1, len(boundaries)):
            for k in range(boundaries[e - 1], boundaries[e]):
                s = [self.advance(group, p, k) for group in s]
                kept[k + 1] = s
                values.append(self.measure(s))
            g_e, h_e = [], []
            for i, cts in enumerate(self.measure(kept[boundaries[e]], which=1)):
                g = np.zeros((age,) + jax.tree_util.tree_leaves(cts)[0].shape[:2] + (n_params,))  # (A, G, C, P)
                for a in range(1, min(age, e) + 1):
                    for k in range(boundaries[e - a + 1] - 1, boundaries[e - a] - 1, -1):  # link e - a's windows
                        cts, ct_p = self.pullback(kept[k][i], p, cts, k)
                        g[a - 1] += np.asarray(ct_p)
                    if a == 1:
                        h_e.append(np.asarray(self._lift(kept[boundaries[e - 1]][i], cts)))
                g_e.append(g)
            gs.append(np.concatenate(g_e, axis=1))
            hs.append(np.concatenate(h_e))
            ls.append(self.measure(kept[boundaries[e - 1]], which=2))
            first = boundaries[max(0, e + 1 - age)]  # the next end reaches back to here
            for k in [k for k in kept if k < first]:
                del kept[k]
        for g, group in enumerate(s):
            _raise_on_flags(group, boundaries[-1] * self.window, self.scene.dt, g * self.group)
        return np.stack(values), (np.stack(gs), np.stack(hs), np.stack(ls))


def chain_aged(g, h, lift_jac, m):
    """The windowed estimate from ensemble-mean Jacobians (module docstring, "windowed").

    Args:
      g: (K, A, C, P): g[n-1, a-1] = d f(s_n) / dp from the sources in link n - a only
        (f = (Y_1..Y_m, O), averaged over members; zero where n - a < 0); A is the age.
      h: (K, C, m): h[n-1] = d f(s_n) / dlam, lam lifting s_{n-1}.
      lift_jac: (K, m, m): lift_jac[n-1] = dY(lift(s_{n-1}, lam)) / dlam at lam = 0.
      m: the number of slow variables (the first m rows of f).
    Returns:
      (K, C, P): the estimate of d<f(s_n)>/dp at every window end n = 1..K.
    """
    k_windows, age, c, p = g.shape
    carried = np.zeros((m, p))  # S: the projected (aged) part of the perturbation of Y
    out = np.empty((k_windows, c, p))
    for n in range(1, k_windows + 1):
        moved = np.zeros((c, p))
        if n > 1:  # s_0 does not depend on p; later, carry S along the lift
            moved = h[n - 1] @ np.linalg.lstsq(lift_jac[n - 1], carried, rcond=None)[0]
        out[n - 1] = moved + g[n - 1, :min(age, n)].sum(axis=0)  # sources up to A windows old: exact
        carried = moved[:m] + (g[n - 1, age - 1, :m] if n >= age else 0.0)  # those A old join S
    return out


def _jackknife(estimate_of, b):
    """(full-sample estimate, jackknife standard error) of estimate_of(weights), weights (B,) summing to 1."""
    full = estimate_of(np.full(b, 1.0 / b))
    loo = []
    for i in range(b):
        w = np.full(b, 1.0 / (b - 1))
        w[i] = 0.0
        loo.append(estimate_of(w))
    loo = np.stack(loo)
    se = np.sqrt((b - 1) / b * np.sum((loo - loo.mean(axis=0)) ** 2, axis=0))
    return full, se


def _mean_se(a, axis=0):
    a = np.asarray(a)
    return a.mean(axis=axis), a.std(axis=axis, ddof=1) / math.sqrt(a.shape[axis])


def _as_params(values, cls, axis=0):
    """The law's parameter class `cls` with leaf i = values taken at i along `axis` (a float where that is 0-d)."""
    values = np.asarray(values, float)
    leaf = lambda a: float(a) if a.ndim == 0 else a  # noqa: E731
    return cls(**{k: leaf(np.take(values, i, axis=axis)) for i, k in enumerate(param_names(cls))})


def sensitivity(
    scene, states, params, n_steps: int, observable, method: str = "windowed", window: int = 100,
    wrt=None, fd_step: float = 0.05, slow: Optional[SlowVariables] = None, links=1, age: int = 3,
    group_size=None,
    checkpoint=None,
):
    """The ensemble mean <O(s_n)> and an estimate of its gradient with respect to params.

    Args:
      scene: the `jaxrot.Scene`.
      states: a batched State of B >= 2 members (`jaxrot.ensemble.stack_states`). Every run starts
        from the forces of the parameters it runs at (recomputed at t = 0, and differentiated).
      params: the scene's law's parameters (`scene.law.Params`, e.g. `jaxrot.ContactParams`) with
        scalar leaves, shared by the members.
      n_steps: the horizon n [steps], a multiple of `window`.
      observable: observable(state) -> a scalar or a (q,) vector, of one member's state.
      method: "windowed" (default), "ad" or "fd"; see the module docstring for
        each one's bias and variance.
      window: W [steps]: the window of "windowed", and the unit in which every
        method runs the members (one compiled program of W steps).
      wrt: for "fd", the leaf name(s) to difference (default every leaf of the law's Params).
      fd_step: for "fd", the relative step h / |p| (h = fd_step where p = 0).
      slow: for "windowed", the `SlowVariables` (default `energy_slow_variables(scene)`).
      links: for "windowed", the spans the chain works in: an int L, links of L windows (L W
        steps; `window=100, links=4` computes what `window=400` would without compiling another
        window), or the increasing link ends [steps], multiples of `window` ending at n_steps (links
        that lengthen as a cooling gas slows did worse there than links of one window).
      age: for "windowed", A [links]: how long a source is followed exactly before only its
        projection onto the slow variables is kept (module docstring); A links should span about a
        collision per sphere. A at least the number of links gives "ad".
      group_size: members stepped together (vmapped); default 1 on a CPU, all elsewhere.
      checkpoint: passed to `jaxrot.rollout` inside each window's reverse pass
        (None stores every step of one window of one member; "step" recomputes them).
    Returns:
      A `SensitivityResult`.
    """
    if method not in METHODS:
        raise ValueError(f"method = {method!r}; choose one of {METHODS}.")
    b, n_steps, window, q = _check_inputs(scene, states, params, n_steps, window, observable)
    names = _check_wrt(wrt, params)
    if method == "windowed":
        boundaries = _check_links(links, n_steps, window)
        age = min(_whole(age, "age", 1), len(boundaries) - 1)
    if method == "fd":
        fd_step = _check_fd_step(fd_step)
    runner = _Runner(scene, states, params, window, observable, slow, group_size, checkpoint)
    n_windows = n_steps // window
    steps = window * np.arange(1, n_windows + 1)
    o = slice(runner.m, None)  # the observable's rows in f (after the slow variables)
    n_params = len(runner.names)
    t0 = time.perf_counter()
    # below, a trailing axis of the observable's q values (1 for a scalar, removed at the end)

    if method == "fd":
        h = _fd_steps(params, names, fd_step)
        _, values = runner.trajectory(n_windows, keep_states=False)
        grad = np.full((n_params, values.shape[-1] - runner.m), np.nan)
        grad_se = np.full_like(grad, np.nan)
        per_member = np.full((b,) + grad.shape, np.nan)
        at_steps, se_at_steps = {}, {}
        for name in names:
            j = runner.names.index(name)
            e = np.zeros(n_params)
            e[j] = h[name]
            _, up = runner.trajectory(n_windows, runner.p + e, keep_states=False)
            _, down = runner.trajectory(n_windows, runner.p - e, keep_states=False)
            quotient = (up[1:, :, o] - down[1:, :, o]) / (2 * h[name])  # (K, B, q)
            mean, se = _mean_se(quotient, axis=1)
            at_steps[name], se_at_steps[name] = mean, se
            grad[j], grad_se[j], per_member[:, j] = mean[-1], se[-1], quotient[-1]
    elif method == "ad":
        kept, values = runner.trajectory(n_windows)
        per_member = np.swapaxes(runner.ad(kept, n_windows)[:, o, :], 1, 2)  # (B, P, q)
        grad, grad_se = _mean_se(per_member)
        at_steps = {k: np.where(steps[:, None] == n_steps, grad[i], np.nan) for i, k in enumerate(runner.names)}
        se_at_steps = {k: np.where(steps[:, None] == n_steps, grad_se[i], np.nan) for i, k in enumerate(runner.names)}
    else:
        values, (gs, hs, ls) = runner.aged_jacobians(boundaries, age)  # (K links, [A,] B, ...)
        steps = window * np.asarray(boundaries[1:])

        def estimate(w):
            mean = lambda a, axis: np.tensordot(a, w, axes=([axis], [0]))  # noqa: E731
            return np.swapaxes(chain_aged(mean(gs, 2), mean(hs, 1), mean(ls, 1), runner.m)[:, o, :], 1, 2)  # (K, P, q)

        full, se = _jackknife(estimate, b)
        grad, grad_se = full[-1], se[-1]
        per_member = None
        at_steps = {k: full[:, i] for i, k in enumerate(runner.names)}
        se_at_steps = {k: se[:, i] for i, k in enumerate(runner.names)}

    value, value_se = _mean_se(values[-1, :, o])
    if q is None:  # a scalar observable: no trailing axis
        value, value_se, grad, grad_se = float(value[0]), float(value_se[0]), grad[..., 0], grad_se[..., 0]
        per_member = None if per_member is None else per_member[..., 0]
        at_steps = {k: a[..., 0] for k, a in at_steps.items()}
        se_at_steps = {k: a[..., 0] for k, a in se_at_steps.items()}
    return SensitivityResult(
        method=method, n_steps=n_steps, window=window, members=b, value=value, value_se=value_se,
        gradient=_as_params(grad, runner.cls), gradient_se=_as_params(grad_se, runner.cls),
        per_member=None if per_member is None else _as_params(per_member, runner.cls, axis=1), steps=steps,
        gradient_at_steps=at_steps, gradient_se_at_steps=se_at_steps, seconds=time.perf_counter() - t0,
    )


def ensemble_mean(scene, states, params, n_steps: int, observable, window: int = 100, group_size=None):
    """The ensemble mean <O(s_k)> and its standard error at every window boundary k W, k = 1..n/W.

    Args: as for `sensitivity` (the forward run only; same compiled programs).
    Returns:
      (steps (K,), mean, se): the boundaries [steps], the members' mean and its standard error
      (spread / sqrt(B)), (K,) each, or (K, q) for an observable of q values.
    """
    steps, members = member_values(scene, states, params, n_steps, observable, window, group_size)
    mean, se = _mean_se(members, axis=1)
    return steps, mean, se


def member_values(scene, states, params, n_steps: int, observable, window: int = 100, group_size=None):
    """Each member's observable at every window boundary: (steps (K,), values (K, B) or (K, B, q)), what
    `ensemble_mean` averages (the forward run alone; the same compiled programs)."""
    b, n_steps, window, q = _check_inputs(scene, states, params, n_steps, window, observable)
    runner = _Runner(scene, states, params, window, observable, None, group_size, None)
    _, values = runner.trajectory(n_steps // window, keep_states=False)
    values = np.asarray(values[1:, :, runner.m:])  # (K, B, q)
    return window * np.arange(1, n_steps // window + 1), values[..., 0] if q is None else values


def gradient_horizon(
    scene, states, params, n_steps: int, observable, wrt: str = None, window: int = 100, horizons=None,
    fd_step: float = 0.05, spread_factor: float = 2.0, group_size=None, checkpoint=None,
):
    """The diagnostic: how the per-member reverse-mode gradient's spread grows with the horizon.

    At each horizon n (default window, 2 window, 4 window, ... up to n_steps,
    and n_steps), the B members' reverse-mode gradients d O(s_n)/d wrt
    (exact per trajectory), their mean, spread and standard error, against
    the central finite difference of the ensemble mean with common random
    numbers (step fd_step |p|), from the same members.

    Args:
      wrt: the parameter leaf (required), a field of the law's Params.
      horizons: horizons [steps], multiples of `window`, at most n_steps.
      spread_factor: the averaged gradient is usable while
        ad_se <= spread_factor fd_se and |ad_mean - fd| <= 2 sqrt(ad_se^2 + fd_se^2).
      others: as for `sensitivity`.
    Returns:
      A `GradientHorizon` (its `table()` is markdown).

    Cost: one forward run, two more for the finite difference, and one
    reverse sweep per horizon (the sum of the horizons).
    """
    b, n_steps, window, _ = _check_inputs(scene, states, params, n_steps, window, observable, vector=False)
    if not isinstance(wrt, str):
        raise ValueError(f"wrt = {wrt!r}; name one leaf among {param_names(params)}.")
    (name,) = _check_wrt(wrt, params)
    fd_step = _check_fd_step(fd_step)
    if isinstance(spread_factor, bool) or not isinstance(spread_factor, (int, float)) or not spread_factor >= 1:
        raise ValueError(f"spread_factor = {spread_factor!r}; give a number >= 1 (e.g. 2).")
    if horizons is None:
        horizons, n = [], window
        while n < n_steps:
            horizons.append(n)
            n *= 2
        horizons.append(n_steps)
    horizons = sorted({_whole(int(n) if isinstance(n, np.integer) else n, "horizon", 1) for n in horizons})
    if not horizons:
        raise ValueError("horizons is empty; give at least one horizon [steps], or None for window, 2 window, ...")
    for n in horizons:
        if n % window or n > n_steps:
            raise ValueError(f"horizon {n} must be a multiple of window = {window} and at most n_steps = {n_steps}.")
    runner = _Runner(scene, states, params, window, observable, None, group_size, checkpoint)
    c = runner.m + 1  # f = (Y, O): O's row is c - 1
    j = runner.names.index(name)
    n_windows = n_steps // window
    h = _fd_steps(params, (name,), fd_step)[name]
    kept, values = runner.trajectory(n_windows)
    e = np.zeros(len(runner.names))
    e[j] = h
    _, up = runner.trajectory(n_windows, runner.p + e, keep_states=False)
    _, down = runner.trajectory(n_windows, runner.p - e, keep_states=False)
    rows = []
    for n in horizons:
        k = n // window
        g = runner.ad(kept, k)[:, c - 1, j]
        fd_mean, fd_se = _mean_se((up[k, :, c - 1] - down[k, :, c - 1]) / (2 * h))
        rows.append((g.mean(), g.std(ddof=1), g.std(ddof=1) / math.sqrt(b), fd_mean, fd_se, values[k, :, c - 1].mean()))
    rows = np.array(rows)
    ad_mean, ad_std, ad_se, fd, fd_se, value = rows.T
    usable = (ad_se <= spread_factor * fd_se) & (np.abs(ad_mean - fd) <= 2 * np.hypot(ad_se, fd_se))
    first_bad = np.flatnonzero(~usable)
    last = len(horizons) if not first_bad.size else first_bad[0]
    horizon = int(horizons[last - 1]) if last else 0
    return GradientHorizon(
        wrt=name, members=b, fd_step=h, steps=np.array(horizons), ad_mean=ad_mean, ad_std=ad_std, ad_se=ad_se,
        fd=fd, fd_se=fd_se, value=value, horizon=horizon, spread_factor=spread_factor,
    )
