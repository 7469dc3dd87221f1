"""jaxrot: differentiable DEM of rigid, rotating, frictional spheres in JAX.

Data flow: Scene -> State -> contacts -> law -> forces -> integrate.
"""

from jaxrot import ensemble, laws, lees_edwards, materials, pool, quaternion, stability, walls
from jaxrot.errors import SimulationError
from jaxrot.laws import SpringDashpotHaffWerner
from jaxrot.lees_edwards import LeesEdwards
from jaxrot.observables import (angular_momentum, contacts_per_sphere, energy, heap_angle, momentum, stress,
                                 wall_forces)
from jaxrot.scene import Scene, box_walls
from jaxrot.walls import Cylinder, Plane, SphereWall, TriangleMesh
from jaxrot.simulate import Trajectory, make_step, rollout, run
from jaxrot.laws import ContactParams, contact_duration, effective_mass, params_from_restitution
from jaxrot.state import State

__all__ = [
    "ContactParams", "Cylinder", "LeesEdwards", "Plane", "SphereWall", "Scene", "TriangleMesh", "SimulationError",
    "SpringDashpotHaffWerner", "State", "Trajectory",
    "angular_momentum", "box_walls", "contact_duration", "contacts_per_sphere", "effective_mass", "energy",
    "heap_angle",
    "ensemble", "laws", "lees_edwards", "make_step", "materials", "momentum", "params_from_restitution", "pool", "quaternion", "rollout", "run",
    "stability", "stress",
    "wall_forces", "walls",
]
