"""FCC lattice in a periodic cubic box, shared by the jaxrot benchmarks and the LAMMPS peer."""

import numpy as np

# Conventional cubic fcc cell: 4 sites, in units of the cell edge.
_BASIS = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 0.0, 0.5], [0.0, 0.5, 0.5]])


def fcc_lattice(n_cells, spacing):
    """Return ``(x, box)`` for ``n_cells**3`` fcc cells (``4 * n_cells**3`` sites).

    ``spacing`` is the nearest-neighbour distance; the cubic cell edge is
    ``spacing * sqrt(2)``.  The box corner is at the origin and the lattice tiles
    the periodic box exactly, so every site has 12 neighbours at ``spacing``.
    Sites are shifted by a quarter of the nearest-neighbour offset so none lies
    on a box face (avoids wrap ambiguity at exactly 0 or L).
    """
    a = spacing * np.sqrt(2.0)
    idx = np.arange(n_cells)
    cells = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), axis=-1).reshape(-1, 1, 3)
    x = (cells + _BASIS[None, :, :]).reshape(-1, 3) * a + 0.25 * a
    box = np.full(3, n_cells * a)
    return x, box
