"""Error flags set inside jit, and the exception the drivers raise from them.

Traced code never raises: it ORs bits into `State.error`. The drivers read the
bits between chunks of steps and turn them into one `SimulationError` that
carries the last good state, so no run loses its data.
"""

import jax.numpy as jnp

NEIGHBOR_OVERFLOW = 1
NON_FINITE = 2
EXCESSIVE_OVERLAP = 4

_MESSAGES = {
    NEIGHBOR_OVERFLOW: "the neighbour list overflowed its capacity",
    NON_FINITE: "a position, velocity or angular velocity became NaN or infinite",
    EXCESSIVE_OVERLAP: (
        "two spheres (or a sphere and a wall) overlapped by more than the scene's "
        "max_overlap fraction of the smaller radius"
    ),
}

_ADVICE = {
    NEIGHBOR_OVERFLOW: "call jaxrot.run, which reallocates the list and recomputes, or allocate a larger one",
    NON_FINITE: "reduce dt or check the parameters and initial state for extreme values",
    EXCESSIVE_OVERLAP: "reduce dt (try a fiftieth of the contact duration) or stiffen k_n",
}


def flag(condition, bit):
    """The int32 `bit` where `condition` holds (any element), else 0."""
    return jnp.where(jnp.any(condition), jnp.int32(bit), jnp.int32(0))


def describe(error: int) -> str:
    parts = [f"{_MESSAGES[b]} ({_ADVICE[b]})" for b in _MESSAGES if error & b]
    return "; ".join(parts) if parts else "no error"


class SimulationError(RuntimeError):
    """A run stopped on an error flag.

    Attributes:
      state: the last good state, the one before the step that raised the flag.
      trajectory: frames recorded up to that state (None if none were asked for).
      error: the raised bit flags.
    """

    def __init__(self, error, state, trajectory=None, dt=None):
        self.error = int(error)
        self.state = state
        self.trajectory = trajectory
        step = int(state.step)
        where = f" at step {step}" + (f" (t = {step * dt:.6g}, dt = {dt:g})" if dt is not None else "")
        super().__init__(
            f"simulation stopped{where}: {describe(self.error)}. "
            "The exception's .state holds the last good state."
        )
