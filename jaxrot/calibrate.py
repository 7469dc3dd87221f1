"""Calibration of contact parameters (mu, gamma_n, gamma_t, ...) against observed motion, with optax.

Small pure pieces, in the style of optax:

- transforms (`log`, `softplus`, `sigmoid`, `identity`) map an unconstrained
  u in R to a physical value (mu >= 0, gamma >= 0, restitution in (0, 1));
  the optimiser works on u.
- residual builders turn a simulation into a vector of residuals r(params)
  (each returns `(r, aux)`, aux carrying the rollout's error flags):
    `trajectory_residuals`: simulated minus observed x / v / omega at recorded frames;
    `observable_residuals`: a user function of the final state (and trajectory)
      minus its observed value (a summary observable);
    `windowed_residuals`: multiple shooting over windows of a long observed
      trajectory, each window started from the observed state.
- `mean_squared(residuals)`: the loss, mean(r^2).
- `fit(loss, base, guess, ...)`: the optimisation loop, with stopping rules,
  a history per iteration, and a `CalibrationError` naming the iteration, the
  parameters and what became non-finite (never a silent divergence).
- `gauss_newton_uncertainty(residuals, result)`: standard errors from the
  curvature of the loss at the optimum, sigma^2 (J^T J)^-1.
- `fit_ensemble_mean(scene, states, base, n_steps, observable, target, guess)`:
  parameters from an ensemble-mean time series <O>(t) of a chaotic flow (a
  cooling curve, a settled height), by Gauss-Newton steps whose Jacobian is an
  ensemble-mean estimate of `jaxrot.sensitivity` (windowed by default;
  per-trajectory gradients are noise there).
- `slip_statistics(scene, trajectory, params)`: the fraction of contact-steps
  that slide (gamma_t |v_s| > mu |F_n|) versus stick, which tells whether mu
  is identifiable from a data set at all (the gradient with respect to mu is
  exactly 0 in sticking contacts).

Example (gamma_n from a bouncing sphere):

    residuals = calibrate.observable_residuals(scene, state0, n_steps, bounce_heights, observed_heights,
                                               record_every=10)
    result = calibrate.fit(calibrate.mean_squared(residuals), base=params, guess={"gamma_n": 3.0})
    result.params["gamma_n"], result.history[-1]["loss"]

All simulation runs use `jaxrot.rollout` (a fixed number of steps; pure).
Its neighbour list must not overflow during a fit: give the scene head-room
(`Scene(capacity_multiplier=...)`); an overflow, excessive overlap or
non-finite state during a fit raises `CalibrationError`.
"""

import dataclasses
import math
import time
import warnings
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxrot import errors, lees_edwards, materials
from jaxrot.contacts import pair_contacts, scene_wall_contacts
from jaxrot.initial import with_forces
from jaxrot.neighbors import rebuild_now
from jaxrot.laws.base import is_params, param_domain, param_names
from jaxrot.laws.lecture import restitution_params  # noqa: F401  (the lecture's law's; kept importable here)
from jaxrot.simulate import Trajectory, grow_neighbors, rollout


class CalibrationError(RuntimeError):
    """A fit stopped because a loss, a gradient or a simulated state was not usable.

    Attributes:
      iteration: the iteration at which it happened (0 is the initial guess).
      params: dict of the fitted parameter values there.
      history: the per-iteration records up to that point.
    """

    def __init__(self, message, iteration=None, params=None, history=()):
        self.iteration = iteration
        self.params = params
        self.history = list(history)
        super().__init__(message)


# ---- transforms ---------------------------------------------------------------------


class Transform(NamedTuple):
    """A bijection from an unconstrained u to a physical value, and its inverse.

    forward(u) -> value; inverse(value) -> u (host-side, raises on a value
    outside the range); `domain` says the range in words for error messages.
    """

    forward: Callable
    inverse: Callable
    domain: str
    contains: Callable


def identity():
    """value = u, any real (a fixed-sign-free quantity)."""
    return Transform(lambda u: u, lambda v: float(v), "any real number", lambda v: np.isfinite(v))


def log(scale=1.0):
    """value = scale exp(u) > 0: scale-free steps, for parameters >= 0 (cannot reach 0)."""
    return Transform(
        lambda u: scale * jnp.exp(u), lambda v: math.log(float(v) / scale), "> 0", lambda v: np.isfinite(v) and v > 0
    )


def softplus(scale=1.0):
    """value = scale log(1 + exp(u)) > 0, linear for large values (can approach 0 smoothly)."""
    return Transform(
        lambda u: scale * jax.nn.softplus(u),
        lambda v: float(np.log(np.expm1(float(v) / scale))),
        "> 0",
        lambda v: np.isfinite(v) and v > 0,
    )


def sigmoid():
    """value = 1 / (1 + exp(-u)) in (0, 1), for a restitution coefficient."""
    return Transform(
        jax.nn.sigmoid,
        lambda v: math.log(float(v) / (1.0 - float(v))),
        "in (0, 1)",
        lambda v: np.isfinite(v) and 0.0 < v < 1.0,
    )


# the default transform of a law's parameter, by its domain (jaxrot.laws.param); of other names fitted
# through a to_params parametrisation
DOMAIN_TRANSFORMS = {">= 0": log, "> 0": log, "any": identity}
DEFAULT_TRANSFORMS = {"restitution": sigmoid}


def _default_transform(name, base):
    if is_params(base) and name in param_names(base):
        return DOMAIN_TRANSFORMS[param_domain(base, name)]
    return DEFAULT_TRANSFORMS.get(name)


def _transforms_for(guess, transforms, base=None):
    out = {}
    transforms = dict(transforms or {})
    for name, value in guess.items():
        t = transforms.pop(name, None)
        if t is None:
            default = _default_transform(name, base)
            if default is None:
                raise ValueError(
                    f"guess has '{name}', which has no default transform; pass transforms={{'{name}': "
                    "calibrate.identity()}} (or log(), softplus(), sigmoid())."
                )
            t = default()
        if not isinstance(t, Transform):
            raise ValueError(f"transforms['{name}'] is a {type(t).__name__}; give e.g. calibrate.log().")
        out[name] = t
    if transforms:
        raise ValueError(f"transforms has {sorted(transforms)}, which are not in guess {sorted(guess)}.")
    return out


# ---- parametrisations ---------------------------------------------------------------


def replace_params(values, base):
    """`base` with the fields named in `values` replaced (the default parametrisation)."""
    return dataclasses.replace(base, **values)


# ---- residuals ----------------------------------------------------------------------


_OBSERVABLE_FIELDS = ("x", "v", "omega", "q")


def _check_array(value, name, shape=None):
    a = np.asarray(value, dtype=float)
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"{name} has shape {a.shape}; expected {tuple(shape)}.")
    bad = ~np.isfinite(a)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name} contains {int(bad.sum())} non-finite value(s) (NaN or inf), the first at index {where}; "
            "drop or interpolate the missing observations (or give them zero weight) before fitting."
        )
    return a


def _observed_fields(observed, fields, shape, name):
    if isinstance(fields, str):
        fields = (fields,)
    for f in fields:
        if f not in _OBSERVABLE_FIELDS:
            raise ValueError(f"fields has {f!r}; choose from {_OBSERVABLE_FIELDS}.")
    out = {}
    for f in fields:
        value = getattr(observed, f, None) if not isinstance(observed, dict) else observed.get(f)
        if value is None:
            raise ValueError(f"{name} has no '{f}'; give a Trajectory or a dict with keys {tuple(fields)}.")
        width = 4 if f == "q" else 3
        out[f] = _check_array(value, f"{name}['{f}']", shape + (width,))
    return out


def _scales(scale, fields):
    scale = scale or {}
    if not isinstance(scale, dict):
        scale = {f: scale for f in fields}
    out = {}
    for f in fields:
        s = float(scale.get(f, 1.0))
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"scale['{f}'] = {s} must be finite and > 0 (the typical size of a residual of '{f}').")
        out[f] = s
    return out


def trajectory_residuals(scene, state, observed, n_steps, record_every, fields=("x",), scale=None, checkpoint=None):
    """Residuals (simulated - observed) / scale at every recorded frame.

    Args:
      scene, state: the scene and the initial state (from `scene.init`); its
        t = 0 forces are re-evaluated for each trial parameter set.
      observed: a `Trajectory` or a dict of arrays (F, N, 3) ((F, N, 4) for q),
        the state after every `record_every` steps, F = n_steps / record_every.
      fields: which of x, v, omega, q enter the residuals.
      scale: a number or dict field -> number dividing that field's residuals
        (units: make x and v residuals comparable); default 1.
      checkpoint: passed to `jaxrot.rollout` (memory of reverse mode).
    Returns:
      residuals(params) -> (r, aux): r is flat (F * N * 3 * len(fields),);
      aux = {"error": the rollout's error flags, "final": final state, "trajectory": frames}.
    """
    fields = (fields,) if isinstance(fields, str) else tuple(fields)
    if record_every is None or n_steps % record_every:
        raise ValueError(f"record_every = {record_every} must divide n_steps = {n_steps}.")
    n_frames = n_steps // record_every
    obs = _observed_fields(observed, fields, (n_frames, scene.n), "observed")
    scales = _scales(scale, fields)
    dtype = state.x.dtype
    obs = {f: jnp.asarray(a, dtype) for f, a in obs.items()}

    def residuals(params):
        s0 = with_forces(scene, state, params)
        final, traj = rollout(scene, s0, params, n_steps, record_every=record_every, checkpoint=checkpoint)
        r = jnp.concatenate([((getattr(traj, f) - obs[f]) / scales[f]).ravel() for f in fields])
        return r, {"error": final.error, "final": final, "trajectory": traj}

    return residuals


def observable_residuals(scene, state, n_steps, observable, target, record_every=None, scale=None, checkpoint=None):
    """Residuals (observable(simulation) - target) / scale of a summary observable.

    Args:
      observable: f(final_state) -> array, or with `record_every`,
        f(final_state, trajectory) -> array (e.g. bounce heights, kinetic
        energies at a few frames, the final height of a pile). Must be traceable.
      target: the observed value(s), shape of the observable's output.
      scale: a number or array (broadcast to target), the size of a typical
        residual (the measurement error); default 1.
    Returns:
      residuals(params) -> (r, aux), aux = {"error", "final", "trajectory" (or None), "value"}.
    """
    target = _check_array(target, "target")
    if scale is None:
        scale = 1.0
    scale = np.broadcast_to(_check_array(scale, "scale"), target.shape)
    if np.any(scale <= 0):
        raise ValueError("scale must be > 0 everywhere (the typical size of each residual).")
    dtype = state.x.dtype
    target_j, scale_j = jnp.asarray(target, dtype), jnp.asarray(scale, dtype)
    # Check the observable's output shape once, on the initial state, before any fit.
    probe = jax.eval_shape(
        lambda s: observable(s) if record_every is None else observable(s, _fake_traj(s, n_steps, record_every)),
        state,
    )
    if tuple(probe.shape) != target.shape:
        raise ValueError(
            f"target has shape {target.shape} but observable returns shape {tuple(probe.shape)}; "
            "give one observed value per output of the observable."
        )

    def residuals(params):
        s0 = with_forces(scene, state, params)
        if record_every is None:
            final, traj = rollout(scene, s0, params, n_steps, checkpoint=checkpoint), None
            value = observable(final)
        else:
            final, traj = rollout(scene, s0, params, n_steps, record_every=record_every, checkpoint=checkpoint)
            value = observable(final, traj)
        r = ((value - target_j) / scale_j).ravel()
        return r, {"error": final.error, "final": final, "trajectory": traj, "value": value}

    return residuals


def _fake_traj(s, n_steps, every):
    if every is None or every <= 0 or n_steps % every:
        raise ValueError(f"record_every = {every} must divide n_steps = {n_steps}.")
    f = n_steps // every
    t = Trajectory.of(s)
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (f,) + a.shape), t)


def window_states(scene, observed, window, params_dtype=None):
    """The observed states where windows start, stacked: a `State` with a leading window axis.

    Window w starts at observed frame w * window. Each start state gets a
    neighbour list rebuilt at its positions with one common capacity (so all
    windows share one compiled scan).
    """
    if scene.pooled:
        raise ValueError("windows of a scene with inserters or outlets (jaxrot.pool) would restart its inserters' "
                         "clocks and counts at every window; fit the whole run from one state instead (trajectory_residuals, observable_residuals).")
    if scene.lees_edwards is not None:
        raise ValueError("windows of a scene with Lees-Edwards boundaries would start each window's images unslid "
                         "(at step 0); fit the whole run from one state instead (trajectory_residuals, "
                         "observable_residuals).")
    x = _check_array(observed.x, "observed.x")
    n_frames = x.shape[0]
    n_windows = (n_frames - 1) // window
    starts = [w * window for w in range(n_windows)]
    get = lambda name, k: None if getattr(observed, name, None) is None else np.asarray(getattr(observed, name)[k])
    extra = 0
    while True:
        first = scene.init(x[0], get("v", 0), get("omega", 0), get("q", 0))
        if extra:
            first = grow_neighbors(scene, first, extra)
        states = []
        overflow = False
        for k in starts:
            s = scene.init(x[k], get("v", k), get("omega", k), get("q", k))
            nb = rebuild_now(scene, first.neighbors, s.x)
            overflow |= bool(nb.did_buffer_overflow)
            states.append(s.replace(neighbors=nb, history=first.history))
        if not overflow:
            break
        extra = max(4, 2 * extra)
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *states)


def windowed_residuals(scene, observed, record_every, window, fields=("x",), scale=None, checkpoint=None):
    """Multiple shooting: residuals over windows of a long trajectory, each started from the observed state.

    A long horizon in a chaotic scene (many spheres colliding) makes the
    gradient of a trajectory loss grow exponentially with the horizon (see
    `benchmarks/gradient_memory.py --horizons`); restarting from the observed
    state every `window` frames keeps each window's sensitivity bounded, at
    the price of needing the full state (x, v, omega, and q if it is fitted)
    at the window starts.

    Args:
      observed: a `Trajectory` (x, v, omega, q) of frames `record_every` steps
        apart; frame 0 is the first start state. With F frames there are
        (F - 1) // window windows; window w starts at frame w * window and is
        compared with frames w * window + 1, ..., (w + 1) * window.
      window: frames per window.

    A restart evaluates the start force from the observed full-step velocity
    (as `scene.init` does) where the original run used the half-step one, an
    O(dt) difference: windowed fits of noise-free data recover parameters to
    about that accuracy (1e-5 relative in tests/test_calibrate.py), not to roundoff.
    Returns:
      residuals(params) -> (r, aux), aux = {"error": OR of the windows' flags, "trajectory": (W, window) frames}.
    """
    fields = (fields,) if isinstance(fields, str) else tuple(fields)
    if not isinstance(window, (int, np.integer)) or window < 1:
        raise ValueError(f"window = {window!r} must be a whole number of frames >= 1.")
    n_frames = np.asarray(observed.x).shape[0]
    n_windows = (n_frames - 1) // window
    if n_windows < 1:
        raise ValueError(f"observed has {n_frames} frames, too few for one window of {window} frames after frame 0.")
    obs = _observed_fields(observed, fields, (n_frames, scene.n), "observed")
    scales = _scales(scale, fields)
    starts = window_states(scene, observed, window)
    dtype = starts.x.dtype
    # targets (W, window, N, 3): frames w*window + 1 .. (w+1)*window
    idx = np.arange(n_windows)[:, None] * window + 1 + np.arange(window)[None, :]
    targets = {f: jnp.asarray(obs[f][idx], dtype) for f in fields}

    def residuals(params):
        def one(error, inputs):
            s, target = inputs
            final, traj = rollout(
                scene, with_forces(scene, s, params), params, window * record_every,
                record_every=record_every, checkpoint=checkpoint,
            )
            r = jnp.concatenate([((getattr(traj, f) - target[f]) / scales[f]).ravel() for f in fields])
            return error | final.error, (r, traj)

        error, (r, traj) = jax.lax.scan(one, jnp.int32(0), (starts, targets))
        return r.ravel(), {"error": error, "trajectory": traj}

    return residuals


def mean_squared(residuals):
    """loss(params) = mean(r^2), returned with the residuals' aux."""

    def loss(params):
        r, aux = residuals(params)
        return jnp.mean(r**2), aux

    return loss


# ---- the fit ------------------------------------------------------------------------


@dataclasses.dataclass
class FitResult:
    """What `fit` found.

    Attributes:
      params: dict of the fitted physical values at the best iterate.
      full_params: the law's parameters they give.
      loss: the loss there.
      history: one dict per iteration: iteration, loss, params (dict), grad
        (dict, d loss / d value), grad_norm (in the optimiser's variables), seconds.
      reason: why it stopped ("loss_tol", "rtol", "gtol", "stalled", "max_iter").
      converged: True if it stopped on loss_tol, rtol or gtol.
      n_iter: iterations taken.
    """

    params: dict
    full_params: Any
    loss: float
    history: list
    reason: str
    converged: bool
    n_iter: int
    transforms: dict = dataclasses.field(repr=False, default=None)
    to_params: Callable = dataclasses.field(repr=False, default=None)
    base: Any = dataclasses.field(repr=False, default=None)


def _validate_guess(base, guess, transforms, to_params):
    if not is_params(base):
        raise ValueError(
            f"base is a {type(base).__name__}; give the law's parameters (e.g. jaxrot.ContactParams) holding "
            "the fixed fields."
        )
    fields = param_names(base)
    if not isinstance(guess, dict) or not guess:
        raise ValueError("guess must be a non-empty dict of the fitted fields and their starting values, e.g. {'mu': 0.4}.")
    for name, value in guess.items():
        if to_params is replace_params and name not in fields:
            raise ValueError(
                f"guess has '{name}', not a field of {type(base).__name__} {fields}; to fit another "
                "parametrisation (e.g. restitution) pass to_params=calibrate.restitution_params(...)."
            )
        v = np.asarray(value, dtype=float)
        if v.shape != ():
            raise ValueError(f"guess['{name}'] has shape {v.shape}; give one number per fitted field.")
        t = transforms[name]
        if not t.contains(float(v)):
            raise ValueError(
                f"guess['{name}'] = {float(v)} is outside its physical range ({name} {t.domain}); "
                f"start from a value {t.domain}."
            )
    for name in fields:
        if name in guess:
            continue
        v = np.asarray(getattr(base, name), dtype=float)
        if not np.all(np.isfinite(v)) or (param_domain(base, name) != "any" and np.any(v < 0)):
            raise ValueError(f"base.{name} = {getattr(base, name)} must be finite and >= 0 (a fixed field).")


def _named(values):
    return {k: float(v) for k, v in values.items()}


def fit(
    loss,
    base,
    guess: dict,
    *,
    transforms: Optional[dict] = None,
    to_params: Callable = replace_params,
    optimizer=None,
    max_iter: int = 100,
    loss_tol: float = 0.0,
    rtol: float = 1e-10,
    gtol: float = 1e-9,
    patience: int = 10,
    zero_gradient: str = "raise",
    verbose: bool = False,
) -> FitResult:
    """Minimise `loss` over the fields in `guess`, the others fixed at `base`.

    Args:
      loss: loss(params) -> scalar, or (scalar, aux) with
        aux["error"] the rollout's error flags (as `mean_squared` returns).
      base: the law's parameters (e.g. `ContactParams`) with the values of the
        fixed fields.
      guess: dict field -> starting value, e.g. {"mu": 0.4, "gamma_t": 3.0}:
        any of the law's parameters by name.
      transforms: dict field -> `Transform`; default by the parameter's domain
        (`jaxrot.laws.param`): `log()` for those >= 0 or > 0 (values stay
        > 0), `identity()` for any real; `sigmoid()` for restitution.
      to_params: (values dict, base) -> the law's parameters; default replaces fields.
      optimizer: an optax `GradientTransformation`; default `optax.lbfgs()`
        (with its zoom line search: few parameters, a smooth loss). It gets the
        extra arguments value, grad, value_fn that L-BFGS needs.
      max_iter: stop after this many iterations.
      loss_tol: stop when the loss is <= loss_tol (noise-free data reach ~0).
      rtol: stop when |L_k - L_{k-1}| <= rtol |L_{k-1}| (no more progress).
      gtol: stop when the gradient norm in the optimiser's variables is <= gtol.
      patience: stop ("stalled", not converged) when the best loss has not
        improved by a relative rtol for this many iterations: a rough loss
        (contacts beginning on different steps as parameters change) can keep
        L-BFGS moving without progress.
      zero_gradient: "raise" (default) or "warn" when the loss does not depend
        on a fitted field at the guess (its gradient is exactly 0: e.g. mu in
        a data set where no contact ever slides).
    Returns:
      A `FitResult`.
    Raises:
      ValueError for a guess outside its physical range; CalibrationError when
      the loss or a gradient is not finite, or a rollout raised an error flag.
    """
    transforms = _transforms_for(guess, transforms, base)
    _validate_guess(base, guess, transforms, to_params)
    if zero_gradient not in ("raise", "warn"):
        raise ValueError(f"zero_gradient = {zero_gradient!r}; choose 'raise' or 'warn'.")
    if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 0):
        raise ValueError(f"max_iter = {max_iter!r} must be a whole number >= 0.")
    if not (isinstance(patience, (int, np.integer)) and patience >= 1):
        raise ValueError(f"patience = {patience!r} must be a whole number of iterations >= 1.")
    names = tuple(guess)
    # strongly typed leaves (np.float64, not Python floats), so the jitted pieces compile once
    dtype = jnp.zeros(()).dtype
    u0 = {k: jnp.asarray(np.asarray(transforms[k].inverse(guess[k]), dtype)) for k in names}

    def values_of(u):
        return {k: transforms[k].forward(u[k]) for k in names}

    def objective(u):
        out = loss(to_params(values_of(u), base))
        value, aux = out if isinstance(out, tuple) else (out, {})
        error = aux.get("error", jnp.int32(0)) if isinstance(aux, dict) else jnp.int32(0)
        return value, error

    value_and_grad = jax.jit(jax.value_and_grad(objective, has_aux=True))

    def value_only(u):
        # the line search sees NaN where the simulation raised flags: it steps back, and an
        # accepted NaN sends the loop to `value_and_grad`, which names the flags
        value, error = objective(u)
        return jnp.where(errors.is_fatal(error), jnp.nan, value)

    # d loss / d value = d loss / d u / (d value / d u), for the history and messages
    dvalue_du = jax.jit(lambda u: {k: jax.grad(lambda x, k=k: transforms[k].forward(x))(u[k]) for k in names})

    if optimizer is None:
        optimizer = optax.lbfgs()
    optimizer = optax.with_extra_args_support(optimizer)
    update = jax.jit(
        lambda grad, state, u, value: optimizer.update(grad, state, u, value=value, grad=grad, value_fn=value_only)
    )
    # optax initialises some counters as weak-typed scalars; strong types avoid a second compilation
    opt_state = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.result_type(a)), optimizer.init(u0))
    u = u0
    history = []
    best = None
    reason = "max_iter"
    t0 = time.perf_counter()
    previous = None

    for it in range(max_iter + 1):
        # A line search (L-BFGS's zoom) has already evaluated the loss and its gradient at the
        # accepted point: reuse them (one gradient per iteration instead of two) unless not finite.
        cached = _from_line_search(opt_state) if it > 0 else None
        if cached is not None and np.isfinite(float(cached[0])):
            (value, error), grad = (cached[0], 0), cached[1]
        else:
            (value, error), grad = value_and_grad(u)
        values = _named(values_of(u))
        value_f = float(value)
        dv = dvalue_du(u)
        grad_phys = {k: float(grad[k]) / float(dv[k]) if float(dv[k]) != 0 else float("nan") for k in names}
        grad_norm = float(jnp.sqrt(sum(jnp.sum(g**2) for g in grad.values())))
        record = {"iteration": it, "loss": value_f, "params": values, "grad": grad_phys, "grad_norm": grad_norm,
                  "seconds": time.perf_counter() - t0}
        _check_step(it, value_f, int(error), grad, values, history)
        history.append(record)
        if verbose:
            print(f"  iter {it:3d}  loss {value_f:.6e}  |g| {grad_norm:.3e}  {values}")
        if it == 0:
            _check_zero_gradient(grad, values, zero_gradient)
        if best is None or value_f < best[0] * (1 - rtol):
            since_best = 0
        else:
            since_best += 1
        if best is None or value_f < best[0]:
            best = (value_f, u, values)
        if value_f <= loss_tol:
            reason = "loss_tol"
            break
        if grad_norm <= gtol:
            reason = "gtol"
            break
        if previous is not None and abs(previous - value_f) <= rtol * abs(previous):
            reason = "rtol"
            break
        if since_best >= patience:
            reason = "stalled"
            break
        if it == max_iter:
            break
        previous = value_f
        updates, opt_state = update(grad, opt_state, u, value)
        u = optax.apply_updates(u, updates)

    _, u_best, values_best = best
    return FitResult(
        params=values_best,
        full_params=to_params({k: jnp.asarray(v) for k, v in values_best.items()}, base),
        loss=best[0],
        history=history,
        reason=reason,
        converged=reason in ("loss_tol", "rtol", "gtol"),
        n_iter=len(history) - 1,
        transforms=transforms,
        to_params=to_params,
        base=base,
    )


def _from_line_search(opt_state):
    """(value, grad) that a line search stored in the optimiser state, or None (no line search)."""
    try:
        value = optax.tree.get(opt_state, "value")
        grad = optax.tree.get(opt_state, "grad")
    except (KeyError, ValueError):
        return None
    if value is None or grad is None:
        return None
    return value, grad


def _check_step(it, value, error, grad, values, history):
    where = f"at iteration {it} with parameters {values}"
    error &= errors.FATAL
    if error:
        raise CalibrationError(
            f"the simulation {where} raised error flags: {errors.describe(error)}. The optimiser stepped to "
            "parameters the scene cannot simulate; start closer, bound the step (e.g. a smaller learning rate) "
            "or reduce dt.",
            it, values, history,
        )
    if not np.isfinite(value):
        raise CalibrationError(
            f"the loss is {value} {where}; the simulation diverged or the observations mismatch. "
            "Check the parameters' range and dt, or fit a shorter horizon (windowed_residuals).",
            it, values, history,
        )
    bad = [k for k, g in grad.items() if not np.isfinite(float(g))]
    if bad:
        raise CalibrationError(
            f"the gradient with respect to {', '.join(bad)} is not finite ({ {k: float(grad[k]) for k in bad} }) "
            f"{where} (loss {value:.6g}); a long chaotic horizon makes gradients explode: fit over windows "
            "(calibrate.windowed_residuals) or a shorter run.",
            it, values, history,
        )


def _check_zero_gradient(grad, values, mode):
    zero = [k for k, g in grad.items() if float(g) == 0.0]
    if not zero:
        return
    message = (
        f"the loss does not depend on {', '.join(zero)} at the guess {values}: the gradient is exactly 0, so "
        f"{', '.join(zero)} cannot be identified from these observations (for mu: no contact slides, see "
        "calibrate.slip_statistics; for a damping: no contact at all). Fix it in `base` instead, change the "
        "data set, or use a smooth law (jaxrot.laws.SmoothSpringDashpotHaffWerner)."
    )
    if mode == "raise":
        raise ValueError(message)
    warnings.warn(message, RuntimeWarning, stacklevel=3)


# ---- uncertainty ----------------------------------------------------------------------


def gauss_newton_uncertainty(residuals, result: FitResult, noise=None):
    """Standard errors of the fitted values from the curvature of the loss at the optimum.

    With residuals r(theta) (n of them, p fitted values) and J = dr/dtheta at
    the optimum, the Gauss-Newton covariance is sigma^2 (J^T J)^-1, sigma^2
    the variance of one residual: `noise`^2 if given (residuals already
    divided by their measurement error give noise=1), else estimated as
    |r|^2 / (n - p). Valid for small, independent, Gaussian errors.

    Returns:
      dict: "std" (field -> standard error), "cov" (p x p, in `order`),
      "order" (the fields), "sigma" (the residual scale used), "n", "p".
    """
    names = tuple(result.params)
    theta = jnp.asarray([result.params[k] for k in names])

    def r_of(theta):
        values = {k: theta[i] for i, k in enumerate(names)}
        return residuals(result.to_params(values, result.base))[0]

    r = np.asarray(r_of(theta))
    jac = np.asarray(jax.jacfwd(r_of)(theta))
    n, p = jac.shape
    if noise is None:
        if n <= p:
            raise ValueError(f"{n} residuals for {p} fitted values: too few to estimate the noise; pass noise=...")
        sigma = float(np.sqrt(np.sum(r**2) / (n - p)))
    else:
        sigma = float(noise)
    jtj = jac.T @ jac
    if np.linalg.matrix_rank(jtj) < p:
        raise ValueError(
            f"J^T J is singular at {result.params}: the observations do not constrain every fitted field "
            "(a zero column means a field the loss does not depend on)."
        )
    cov = sigma**2 * np.linalg.inv(jtj)
    return {"std": dict(zip(names, np.sqrt(np.diag(cov)).tolist())), "cov": cov, "order": names,
            "sigma": sigma, "n": n, "p": p}


# ---- diagnostics ----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EnsembleFitResult:
    """What `fit_ensemble_mean` found.

    Attributes:
      params: dict name -> fitted value (the guessed names).
      full_params: the law's parameters they give.
      loss: mean squared scaled residual there.
      history: one dict per evaluation, in order: kind ("forward": the ensemble mean at params;
        "jacobian": the Jacobian's estimate there), params (dict), loss (forward; inf, with an
        "error" message, where a trial step's run raised a flag or its values were refused: the
        step is rejected) and seconds.
      reason: why it stopped ("rtol": the last accepted step changed every value by less than
        rtol, relative; "noise": by less than `noise_stop` of its noise; "max_iter"; "stalled": no
        step lowered the loss).
      converged: reason is "rtol" or "noise".
      forward_runs, jacobians: how many of each it took.
      steps: the window boundaries [steps]; the residuals are taken at the link ends among them
        ("windowed"), at all of them ("fd") or at the last ("ad").
      mean: the ensemble mean at every boundary, at params.
      params_se: dict name -> the standard error of the fitted value from the noise of the model's
        and the data's means (see `fit_ensemble_mean`), linearised with the last Jacobian the fit
        took: the guess's unless a step failed, so a rough figure when the fit went far (measured
        1.8x apart between a fit ended on the guess's Jacobian and one on a fresh one); fit again
        from the result for one at the end.
    """

    params: dict
    full_params: Any
    loss: float
    history: list
    reason: str
    converged: bool
    forward_runs: int
    jacobians: int
    steps: np.ndarray
    mean: np.ndarray
    params_se: dict


def fit_ensemble_mean(scene, states, base, n_steps, observable, target, guess, scale=None, window=100,
                      gradient_states=None, links=1, age=3, max_iter=12, rtol=2e-3, damping=1e-3,
                      method="windowed", fd_step=0.05, target_se=None, noise_stop=1.0):
    """Fit parameters so that an ensemble mean along the run, <O(s_k)>(p), matches `target`.

    Past the gradient horizon (`jaxrot.sensitivity.gradient_horizon`) a per-trajectory gradient
    is noise, so `fit` cannot be used on a long run of a granular flow. This fits the ensemble
    mean itself: residuals r_k = (<O(s_k)>(p) - target_k) / scale_k at the link ends k of
    `jaxrot.sensitivity.sensitivity(..., method="windowed")` (every window boundary for "fd",
    the last for "ad"), minimised by Levenberg-Marquardt
    steps in log p (every fitted value stays positive) with the Jacobian
    d<O(s_k)>/dp from that windowed estimate (or from another of `sensitivity`'s methods:
    `method`). The Jacobian is recomputed only when a step fails
    to lower the loss (a chord method: a Jacobian off by some per cent slows the convergence a
    little). The fit stops where J^T r = 0 for the Jacobian J it holds: with a residual r left
    at the minimum (the two ensembles' noise, a model that cannot match the data) that point
    differs from the loss's minimum by about J's relative error times the parameters' error
    that r stands for, small next to that error; where r -> 0 both are the same point.

    Noise. The fitted values carry the noise of the two means: the model's B members (their
    covariance across the boundaries, from the members' values) and the data's (`target_se`,
    taken independent from boundary to boundary). Linearised, the fitted log p has covariance
    C = A J^T (S_model + S_data) J A, A = (J^T J)^-1, S the residuals' covariances: the result's
    `params_se`. A step smaller than that noise only follows it, so the fit stops ("noise") once
    a nearly undamped accepted step moved every fitted log value by at most `noise_stop` of its
    standard deviation (the pile of benchmarks/results/calibrate_pile.md went on for five more
    runs at its noise floor). With the data's own members (common random numbers, a synthetic
    check) the two noises are one and cancel: pass noise_stop=0 to converge to the truth.

    Args:
      scene, states: the scene and a batched State of its members (`ensemble.stack_states`):
        the members whose mean is fitted, held fixed (common random numbers).
      base: the law's parameters (`scene.law.Params`, scalar leaves); fields not in `guess` keep
        their values.
      n_steps: the run [steps], a multiple of `window`.
      observable: observable(state) -> a scalar, or a (q,) vector of several observables (e.g. the
        translational and the rotational kinetic energy: one windowed estimate gives both).
      target: (n_steps / window,) (or (n_steps / window, q)) the observed ensemble mean at steps
        window, 2 window, ..., n_steps.
      guess: dict name -> starting value (> 0) of the fields to fit.
      scale: target's shape, or broadcastable to it: residual scales (default |target|: relative residuals).
      window, links, age: as for `jaxrot.sensitivity.sensitivity` (links and age: "windowed" only).
      gradient_states: the members of the windowed estimate (default `states`); fewer members
        than `states` make the Jacobian cheaper (its noise only slows convergence).
      max_iter: the most Levenberg-Marquardt steps tried.
      rtol: stop when an accepted, nearly undamped step (lam <= 1e-2) changed every fitted value by
        less than this, relative.
      damping: the starting Levenberg-Marquardt damping lambda (times diag J^T J).
      method: the Jacobian's estimator, as for `jaxrot.sensitivity.sensitivity`: "windowed"
        (default; a gas past its horizon), "fd" (a central difference of the gradient members'
        mean in each fitted value, 1 + 2 P forward runs of them: where no slow variables carry
        the response, e.g. a pile at rest, given many members), or "ad" (within the horizon; it
        gives the gradient at n_steps only: one residual per observable, at n_steps).
      fd_step: for "fd", the relative step h / p.
      target_se: the standard error of `target` (its shape, or broadcastable to it), e.g. the data
        ensemble's spread / sqrt(its members); None: exact data.
      noise_stop: stop once a nearly undamped accepted step is within this many standard deviations
        of the fit's noise in every fitted value (0: never; see Noise above).
    Returns:
      An `EnsembleFitResult`.
    """
    from jaxrot import sensitivity

    if not (is_params(base) and isinstance(base, scene.law.Params)):
        raise ValueError(f"base is a {type(base).__name__}; give this scene's law's parameters, "
                         f"{scene.law.Params.__name__}(...), holding the values that are not fitted.")
    names = param_names(base)
    if not isinstance(guess, dict) or not guess:
        raise ValueError(f"guess = {guess!r}; give a dict of starting values of the fields to fit, e.g. "
                         f"{{{names[-1]!r}: {float(getattr(base, names[-1]))!r}}}.")
    for name, value in guess.items():
        if name not in names:
            raise ValueError(f"guess names {name!r}; choose among {names}.")
        if not (isinstance(value, (int, float, np.floating)) and math.isfinite(value) and value > 0):
            raise ValueError(f"guess[{name!r}] = {value!r}; give a finite value > 0 (the fit works in log p).")
    for name, value, ok, what in (
        ("n_steps", n_steps, lambda v: v > 0, "an int > 0, a multiple of window"),
        ("window", window, lambda v: v > 0, "an int > 0 (steps per window)"),
        ("age", age, lambda v: v >= 1, "an int >= 1 (links a source is followed exactly)"),
        ("max_iter", max_iter, lambda v: v >= 1, "an int >= 1"),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not ok(value):
            raise ValueError(f"{name} = {value!r}; give {what}.")
    for name, value in (("rtol", rtol), ("damping", damping)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not (
                math.isfinite(value) and value > 0):
            raise ValueError(f"{name} = {value!r}; give a finite value > 0.")
    if isinstance(noise_stop, bool) or not isinstance(noise_stop, (int, float, np.floating)) or not (
            math.isfinite(noise_stop) and noise_stop >= 0):
        raise ValueError(f"noise_stop = {noise_stop!r}; give a finite number >= 0 (0: no stop at the noise).")
    if n_steps % window:
        raise ValueError(f"n_steps = {n_steps} is not a multiple of window = {window}.")
    if method not in sensitivity.METHODS:
        raise ValueError(f"method = {method!r}; choose one of {sensitivity.METHODS}.")
    # the members and the finite-difference step, before any run
    gradient_states = states if gradient_states is None else gradient_states
    _, _, _, q = sensitivity._check_inputs(scene, states, base, n_steps, window, observable)
    if gradient_states is not states:
        sensitivity._check_inputs(scene, gradient_states, base, n_steps, window, observable)
    if method == "fd":
        fd_step = sensitivity._check_fd_step(fd_step)
    n_windows = n_steps // window
    target = np.asarray(target, float)
    want = (n_windows,) if q is None else (n_windows, q)
    if target.shape != want:
        raise ValueError(f"target has shape {target.shape}; give the observed mean at every window boundary, "
                         f"shape (n_steps / window,) + the observable's shape = {want}.")
    try:
        scale = np.abs(target) if scale is None else np.broadcast_to(np.asarray(scale, float), target.shape)
    except ValueError:
        raise ValueError(f"scale has shape {np.shape(scale)}; give target's shape {target.shape} or one that "
                         "broadcasts to it (e.g. one scale per observable).") from None
    if not np.all(np.isfinite(target)) or not np.all(np.isfinite(scale) & (scale > 0)):
        raise ValueError("target and scale must be finite and the scales > 0 (a zero target needs an explicit scale).")
    try:
        target_se = np.zeros(target.shape) if target_se is None else np.broadcast_to(
            np.asarray(target_se, float), target.shape)
    except ValueError:
        raise ValueError(f"target_se has shape {np.shape(target_se)}; give target's shape {target.shape} or one "
                         "that broadcasts to it.") from None
    if not np.all(np.isfinite(target_se) & (target_se >= 0)):
        raise ValueError("target_se must be finite and >= 0 (the data's standard errors).")
    fitted = tuple(guess)
    # the residuals' boundaries: the windowed estimate's link ends; every boundary for "fd", the last for "ad"
    if method == "windowed":
        at = np.asarray(sensitivity._check_links(links, n_steps, window)[1:]) - 1
    else:
        at = np.arange(n_windows) if method == "fd" else np.array([n_windows - 1])
    n_residuals = len(at) * (q or 1)
    if n_residuals < len(fitted):
        raise ValueError(f"{n_residuals} residual(s) for {len(fitted)} fitted values {fitted}: they cannot fix them "
                         "all; fit fewer values, or give more observables or boundaries (method 'ad' has one per "
                         "observable, at n_steps).")
    history = []

    def full(values):
        return replace_params(dict(zip(fitted, values)), base)

    def forward(values, first=False):
        t = time.perf_counter()
        entry = {"kind": "forward", "params": dict(zip(fitted, map(float, values)))}
        try:
            _, members = sensitivity.member_values(scene, states, full(values), n_steps, observable, window)
            mean = members.mean(axis=1)
            loss = float(np.mean(((mean - target) / scale)[at] ** 2))
        except (errors.SimulationError, ValueError) as e:  # a flag raised, or the law refused the values
            if first:
                raise
            members, loss = None, math.inf  # a rejected step: the damping grows and the step shrinks
            entry["error"] = str(e)
        history.append({**entry, "loss": loss, "seconds": time.perf_counter() - t})
        return members, loss

    def jacobian(values):
        t = time.perf_counter()
        how = {"windowed": dict(links=links, age=age), "fd": dict(wrt=fitted, fd_step=fd_step), "ad": {}}[method]
        try:
            r = sensitivity.sensitivity(scene, gradient_states, full(values), n_steps, observable, method=method,
                                        window=window, **how)
        except errors.SimulationError as e:  # the fit's record so far goes with it
            raise CalibrationError(
                f"the {method} Jacobian's run at {dict(zip(fitted, map(float, values)))} raised a flag: {e}",
                iteration=sum(h["kind"] == "forward" for h in history) - 1,
                params=dict(zip(fitted, map(float, values))), history=history) from e
        history.append({"kind": "jacobian", "params": dict(zip(fitted, map(float, values))),
                        "seconds": time.perf_counter() - t})
        # d r_k / d log p = (d<O_k>/dp) p / scale_k, rows (link end, observable)
        rows = np.isin(np.asarray(r.steps), window * (at + 1))  # the estimate's rows at the residuals' boundaries
        jac = np.stack([np.reshape(np.asarray(r.gradient_at_steps[k])[rows], (len(at), -1)) for k in fitted], axis=-1)
        return (jac * values / np.reshape(scale[at], (len(at), -1, 1))).reshape(-1, len(fitted))

    def checked(jac, values):
        """The Jacobian, or a clear error where a fitted value does not move the residuals."""
        bad = [k for k, col in zip(fitted, jac.T) if not (np.all(np.isfinite(col)) and np.any(col != 0))]
        if bad:
            raise ValueError(
                f"the {method} Jacobian of the residuals with respect to {bad} is zero or not finite at "
                f"{dict(zip(fitted, map(float, values)))}: the observable does not see them there (e.g. mu in a "
                "frictionless or contact-free run); fit other fields, or an observable they change.")
        return jac

    def residuals(members):
        return ((members.mean(axis=1) - target) / scale)[at].reshape(-1)

    def log_sd(jac, members):
        """The fitted log values' standard deviations from the two means' noise (Noise above)."""
        a = np.linalg.pinv(jac.T @ jac)
        # each member's deviation from the mean, as residuals (B, rows), projected on J: (B, P)
        b = members.shape[1]
        dev = np.moveaxis(((members - members.mean(axis=1, keepdims=True)) / scale[:, None])[at], 1, 0)
        g = dev.reshape(b, -1) @ jac
        noise = g.T @ g / (b - 1) / b + jac.T @ ((target_se / scale)[at].reshape(-1, 1) ** 2 * jac)
        return np.sqrt(np.maximum(np.diag(a @ noise @ a), 0.0))

    values = np.array([float(guess[k]) for k in fitted])
    members, loss = forward(values, first=True)
    jac = checked(jacobian(values), values)
    fresh, lam, reason = True, damping, "max_iter"
    for _ in range(max_iter):
        jtj = jac.T @ jac
        step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj)), -jac.T @ residuals(members))
        trial = values * np.exp(step)
        trial_members, trial_loss = forward(trial)
        if trial_loss < loss:
            values, members, loss, fresh = trial, trial_members, trial_loss, False
            # converged when a step that was nearly undamped (lam <= 1e-2: within about 1 % of the
            # Gauss-Newton step) is below rtol, or within the noise; a heavily damped step is short
            # far from the minimum too
            if lam <= 1e-2 and np.max(np.abs(np.expm1(step))) < rtol:
                reason = "rtol"
                break
            if lam <= 1e-2 and noise_stop > 0 and np.all(np.abs(step) <= noise_stop * log_sd(jac, members)):
                reason = "noise"
                break
            lam = max(lam / 10, 1e-12)
        elif not fresh and "error" not in history[-1]:  # the chord's Jacobian is from elsewhere: take it here
            jac = checked(jacobian(values), values)
            fresh = True
        else:  # a fresh Jacobian's step failed, or the trial left the law's domain or raised a flag: shorten it
            lam = max(lam, 1e-3) * 10
            if lam > 1e6:
                reason = "stalled"
                break
    return EnsembleFitResult(
        params=dict(zip(fitted, map(float, values))), full_params=full(values), loss=loss, history=history,
        reason=reason, converged=reason in ("rtol", "noise"),
        forward_runs=sum(h["kind"] == "forward" for h in history),
        jacobians=sum(h["kind"] == "jacobian" for h in history), steps=window * np.arange(1, n_windows + 1),
        mean=members.mean(axis=1),
        params_se=dict(zip(fitted, map(float, values * log_sd(jac, members)))),
    )


def slip_statistics(scene, trajectory, params):
    """Fraction of contact-steps that slide versus stick in a recorded run.

    A contact-step is one contact (sphere-sphere pair, counted once, or
    sphere-wall) at one recorded frame. Which contacts slide the law says
    (`law.sliding`); for the lecture's law a contact slides when
    gamma_t |v_s| > mu |F_n| (the Coulomb branch, where the force depends on
    mu) and sticks otherwise (the viscous branch, where d F / d mu = 0). mu is
    identifiable only from data with sliding contact-steps; gamma_t only from
    sticking ones. The contacts are taken as new (the law's initial history).

    The law saw the half-step velocities v(t) - dt/2 F(t)/m (and likewise
    omega), reconstructed here from each frame's force and torque (exact for
    `damping_velocity="half_step"`). With record_every > 1 the frames are a
    sample of the steps.

    Args:
      trajectory: a `Trajectory` (from `jaxrot.run` or `rollout` with record_every).
    Returns:
      dict: contact_steps, sliding, sticking (counts), sliding_fraction,
      sticking_fraction, and the same counts split into "pairs" and "walls".
    """
    dtype = jnp.asarray(trajectory.x).dtype
    p = params.astype(dtype)
    mass = jnp.asarray(scene.mass, dtype)[:, None]
    inertia = jnp.asarray(scene.inertia, dtype)[:, None]
    radius = jnp.asarray(scene.radius, dtype)
    n = scene.n
    idx = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int32).reshape(n, max(n - 1, 0))
    if n > 2000:
        raise ValueError(f"slip_statistics checks all pairs; N = {n} is too many (at most 2000), pass a subset of frames.")
    idx = jnp.asarray(idx)

    def counts(c, upper):
        history = scene.law.init_history(c.mask.shape, dtype)
        sliding = scene.law.sliding(c, materials.per_contact(p, c), history) & c.mask & upper
        return jnp.sum(c.mask & upper), jnp.sum(sliding)

    @jax.jit
    def frame(x, v, omega, force, torque, step, active):
        v_seen = v - 0.5 * scene.dt * force / mass
        w_seen = omega - 0.5 * scene.dt * torque / inertia
        d, offset, image_velocity = lees_edwards.pair_terms_now(scene, x, jnp.asarray(idx), step)
        species = materials.species_arrays(scene)[0]
        pairs = pair_contacts(d, v_seen, w_seen, radius, idx, offset, scene.contact_arm, mass[:, 0], species,
                              image_velocity)
        upper = idx > jnp.arange(n)[:, None]  # each pair once
        if active is not None:  # a pool's waiting spheres touch nothing
            upper = upper & active[:, None] & active[jnp.minimum(idx, n - 1)]
        # moving walls at the frame's time, with their motions' own parameters (a trajectory has no State.walls)
        walls = scene_wall_contacts(scene, x, v_seen, w_seen, t=step.astype(dtype) * scene.dt, active=active)
        return counts(pairs, upper) + counts(walls, jnp.ones(walls.mask.shape, bool))

    totals = np.zeros(4, dtype=np.int64)
    for t in range(len(trajectory)):
        out = frame(*(jnp.asarray(getattr(trajectory, f)[t]) for f in ("x", "v", "omega", "force", "torque", "step")),
                    None if getattr(trajectory, "active", None) is None else jnp.asarray(trajectory.active[t]))
        totals += np.asarray([int(o) for o in out])
    pair_contacts_n, pair_sliding, wall_contacts_n, wall_sliding = (int(a) for a in totals)
    total = pair_contacts_n + wall_contacts_n
    sliding = pair_sliding + wall_sliding
    frac = sliding / total if total else float("nan")
    return {
        "contact_steps": total,
        "sliding": sliding,
        "sticking": total - sliding,
        "sliding_fraction": frac,
        "sticking_fraction": 1.0 - frac if total else float("nan"),
        "pairs": {"contact_steps": pair_contacts_n, "sliding": pair_sliding},
        "walls": {"contact_steps": wall_contacts_n, "sliding": wall_sliding},
    }
