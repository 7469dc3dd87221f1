"""The smooth variants of the lecture's law, now `jaxrot.laws.smooth` (this name is kept for existing code)."""

from jaxrot.laws.smooth import SmoothSpringDashpotHaffWerner, smooth_haff_werner_tangential, soft_coulomb_scale

__all__ = ["SmoothSpringDashpotHaffWerner", "smooth_haff_werner_tangential", "soft_coulomb_scale"]
