"""Error and warning flags set inside jit, and the exception the drivers raise from them.

Traced code never raises: a step ORs bits into `State.error`, which only ever
gains bits. Fatal bits (`FATAL`) mean the step can no longer be trusted: from
that step on the state stops changing (`rollout`, `make_step`'s step and the
ensembles keep the state before the step that raised it). The other bits are
warnings: the run goes on and the drivers report them.

- `NEIGHBOR_OVERFLOW` (fatal): the neighbour list (or a cell of its grid) had
  no slot left, so a pair may be missing. With the default capacity it needs
  overlaps beyond the guard; `jaxrot.run` then grows the list and recomputes.
- `NON_FINITE` (fatal): a position, velocity or angular velocity became NaN or inf.
- `UNRESOLVED_CONTACT` (fatal): an overlap beyond the guard (`Scene(max_overlap=...)`)
  that grew by more than `UNRESOLVED_FRACTION` of itself in one step: the
  approach is too fast for dt, the integration fails there.
- `LARGE_OVERLAP` (warning): an overlap beyond the guard reached over many
  steps: a spring soft for the impact speed (the peak overlap of a linear
  contact is v sqrt(m_eff / k_n)); LAMMPS runs such scenes, so does jaxrot,
  and the drivers warn.
- `POOL_EMPTY` (warning): an inserter with a `count` was due more spheres than
  the pool had waiting (`jaxrot.pool`): it inserts the rest when spheres leave.

At the driver boundary `describe` names the bits with advice, `check(state)`
raises a `SimulationError` for fatal ones (for a user's own `lax.scan`).
"""

import jax.numpy as jnp

NEIGHBOR_OVERFLOW = 1
NON_FINITE = 2
LARGE_OVERLAP = 4
UNRESOLVED_CONTACT = 8
POOL_EMPTY = 16
EXCESSIVE_OVERLAP = LARGE_OVERLAP  # the bit's earlier name

FATAL = NEIGHBOR_OVERFLOW | NON_FINITE | UNRESOLVED_CONTACT
WARNINGS = LARGE_OVERLAP | POOL_EMPTY

# an overlap beyond the guard that grows by more than this fraction of itself in one step is unresolved:
# a linear contact resolved in dt = t_c / m steps grows by about (pi / m) cot(omega t) of itself per step,
# so at t_c / 50 only a collision reaching four times the guard gets there
UNRESOLVED_FRACTION = 0.25

_MESSAGES = {
    NEIGHBOR_OVERFLOW: "the neighbour list overflowed its capacity",
    NON_FINITE: "a position, velocity or angular velocity became NaN or infinite",
    UNRESOLVED_CONTACT: (
        "a contact overlapped by more than the scene's max_overlap fraction of the smaller radius and its overlap "
        f"grew by more than {UNRESOLVED_FRACTION:g} of itself in one step: the approach is too fast for dt, "
        "the collision is not resolved"
    ),
    LARGE_OVERLAP: (
        "two spheres (or a sphere and a wall) overlapped by more than the scene's max_overlap fraction of the "
        "smaller radius, reached over many steps: the spring is soft for these impact speeds (a linear contact's "
        "peak overlap is v sqrt(m_eff / k_n))"
    ),
    POOL_EMPTY: "an inserter was due more spheres than the pool had waiting (inactive)",
}

_ADVICE = {
    NEIGHBOR_OVERFLOW: (
        "call jaxrot.run, which grows the list and recomputes, or allocate more: the default capacity "
        "(Scene(capacity=None)) holds every configuration within the overlap guard"
    ),
    NON_FINITE: "reduce dt or check the parameters and initial state for extreme values",
    UNRESOLVED_CONTACT: (
        "reduce dt (the fastest approach must move a contact by well under a quarter of its overlap per step)"
    ),
    LARGE_OVERLAP: (
        "the run goes on; for smaller overlaps stiffen k_n (overlaps scale as k_n^-1/2) or lower the impact "
        "speeds; Scene(max_overlap=...) moves the threshold (and sizes the neighbour capacity for it)"
    ),
    POOL_EMPTY: "give the scene more spheres (the pool's size), a smaller Inserter count, or an Outlet that frees them",
}


def flag(condition, bit):
    """The int32 `bit` where `condition` holds (any element), else 0."""
    return jnp.where(jnp.any(condition), jnp.int32(bit), jnp.int32(0))


def from_overlap_bits(bits):
    """The flags of a compiled kernel's overlap guard (int32, any shape): its bit 1, an overlap beyond the
    guard, is LARGE_OVERLAP; its bit 2, one that also grew too fast for dt, UNRESOLVED_CONTACT."""
    return (jnp.where((bits & 1) != 0, LARGE_OVERLAP, 0) | jnp.where((bits & 2) != 0, UNRESOLVED_CONTACT, 0)).astype(
        jnp.int32)


def is_fatal(error):
    """True where `error` (an int, or a traced int32) holds a fatal bit."""
    return (error & FATAL) != 0


def describe(error: int) -> str:
    parts = [f"{_MESSAGES[b]} ({_ADVICE[b]})" for b in _MESSAGES if error & b]
    return "; ".join(parts) if parts else "no error"


def check(state, dt=None):
    """Raise `SimulationError` if `state` (one, or a batch) carries a fatal flag; else return it.

    For a user's own `lax.scan` of `jaxrot.make_step`'s step: the flags stay in
    `state.error` and the state stops changing at the first fatal one.
    """
    import numpy as np

    error = np.bitwise_or.reduce(np.asarray(state.error).reshape(-1))
    if int(error) & FATAL:
        raise SimulationError(int(error), state, dt=dt, frozen=True)
    return state


class SimulationError(RuntimeError):
    """A run stopped on an error flag.

    Attributes:
      state: the last good state, the one before the step that raised the flag.
      trajectory: frames recorded up to that state (None if none were asked for).
      error: the raised bit flags.
    """

    def __init__(self, error, state, trajectory=None, dt=None, frozen=False):
        self.error = int(error)
        self.state = state
        self.trajectory = trajectory
        steps = [int(s) for s in jnp.ravel(jnp.asarray(state.step))]
        step = steps[0] if len(steps) == 1 else max(steps)
        where = f" at step {step}" + (f" (t = {step * dt:.6g}, dt = {dt:g})" if dt is not None else "")
        kept = (
            "The state stopped changing at the flag: .state is the last good state."
            if frozen else "The exception's .state holds the last good state."
        )
        super().__init__(f"simulation stopped{where}: {describe(self.error)}. {kept}")
