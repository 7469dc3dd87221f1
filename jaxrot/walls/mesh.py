"""Triangle meshes (from STL, OBJ or arrays): exact sphere-triangle contact with each face, edge and vertex,
every touch counted once.

The mesh is a two-sided surface of triangles, felt from both sides (as a
`Revolution`). Each sphere sees the triangles listed for its cell of a static
grid in the mesh's still frame (its own candidate search: built once, so it
never rebuilds; a moving mesh takes the spheres into that frame); each
candidate is one contact column. For a candidate triangle the point Q nearest
the centre c lies on its face, on one of its edges or at a vertex, and the
touch is kept only where Q is a local minimum of the distance over the whole
mesh, counted once:

- a face touch (c above the triangle) is always kept (two faces of a concave
  corner both push, as two planes would);
- an edge touch is kept unless the triangle across that edge has c above it
  (then its face, or another feature of it, is nearer); where both
  triangles touch at the edge (a convex ridge), the edge counts once;
- a vertex touch is kept only if no edge out of the vertex leads nearer to c
  (otherwise a face or an edge there owns the touch), and counts once.

Coplanar neighbours form a flat facet, which keeps one face touch: near
their common edge (within 256 roundoffs of the run's dtype) both triangles
claim the centre and the lower one keeps it, so a sphere rolling across the
shared edge of coplanar triangles, or over a vertex where many meet, feels
one plane, with the arithmetic of `Plane` (a box of triangles is the box of
planes to the last bit where a sphere touches one or two faces).
A contact keeps the law's history (a
tangential spring) while it stays on one flat facet (coplanar triangles joined
by edges), whatever triangle or grid cell it is in (`jaxrot.walls.remap_history`);
across a ridge between facets it starts afresh.
"""

import dataclasses
import functools
import hashlib
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxrot.vector import Vec3, dot, safe_sqrt
from jaxrot.walls.base import Wall, positive

FLAT = 1e-12  # neighbours whose unit normals differ by less (1 - |n . n'|) are coplanar: one facet
MAX_CELLS = 2_000_000  # the candidate grid's cells at most (an int32 each); larger meshes get larger cells


@dataclasses.dataclass(frozen=True, eq=False)
class TriangleMesh(Wall):
    """A surface of triangles, e.g. a hopper or a box loaded from STL (`TriangleMesh.load`).

    Args:
      vertices: (V, 3) vertex positions (exact duplicates are merged, as STL
        files repeat each vertex per triangle).
      faces: (F, 3) int, the vertices of each triangle (any winding; the
        surface is two-sided). Every edge belongs to one or two triangles (a
        manifold surface, open or closed); degenerate triangles are refused.
      reach: the largest sphere radius the candidate grid serves: every
        triangle within `reach` of a sphere's centre is among its candidates.
        None: the scene's largest radius (`Scene` fills it in).
      cell: the grid's cell size (default reach / 2, larger where the mesh
        would need over 2e6 cells). Columns (candidates per sphere) = the
        most triangles within reach of any cell: smaller cells give fewer
        (a floor of triangles of legs 2 reach: 14 at `reach`, 10 at reach / 2,
        whose contacts cost a third) at a longer build and a larger table
        (`benchmarks/mesh_cost.py`).
      species, motion: see `jaxrot.walls.Wall`; a motion turns about the
        vertices' centroid unless it names a centre.
    """

    kind = "mesh"
    vertices: np.ndarray
    faces: np.ndarray
    reach: Optional[float] = dataclasses.field(default=None, kw_only=True)
    cell: Optional[float] = dataclasses.field(default=None, kw_only=True)

    def __post_init__(self):
        v = np.asarray(self.vertices, dtype=float)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3 or not np.all(np.isfinite(v)):
            raise ValueError(f"TriangleMesh vertices must be (V, 3) finite points, V >= 3; got shape {v.shape}.")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) < 1 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"TriangleMesh faces must be (F, 3) whole numbers (vertex indices), F >= 1; got shape "
                             f"{f.shape} of {f.dtype}.")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"TriangleMesh faces index vertices {f.min()}..{f.max()}; there are {len(v)} vertices "
                             "(indices 0 .. V-1).")
        unique, inverse = np.unique(v, axis=0, return_inverse=True)
        if len(unique) < len(v):  # STL: every triangle repeats its vertices
            v, f = unique, inverse.reshape(-1)[f]
        f = f.astype(np.int64)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
        scale = np.max(np.ptp(v, axis=0))
        bad = np.flatnonzero((area2 <= 1e-14 * scale * scale) | (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2])
                             | (f[:, 0] == f[:, 2]))
        if bad.size:
            raise ValueError(f"TriangleMesh face {bad[0]} ({f[bad[0]].tolist()}) is degenerate (no area); remove it.")
        if len(np.unique(np.sort(f, axis=1), axis=0)) < len(f):
            raise ValueError("TriangleMesh has the same triangle twice; remove the copy (it would push twice).")
        for name in ("reach", "cell"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, positive(getattr(self, name), f"TriangleMesh {name}"))
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        self._topology  # refuse a non-manifold mesh here, not at the first step
        if self.motion is not None and self.motion.center is None:  # turning about the mesh's centroid
            object.__setattr__(self, "motion", dataclasses.replace(self.motion, center=v.mean(axis=0)))
        self._check_common()

    @classmethod
    def load(cls, path, **kw):
        """A mesh from a file meshio reads (STL, OBJ, PLY, VTK, ...); quads are split in two triangles."""
        import meshio

        m = meshio.read(path)
        faces = []
        for block in m.cells:
            if block.type == "triangle":
                faces.append(block.data)
            elif block.type == "quad":
                q = block.data
                faces += [q[:, [0, 1, 2]], q[:, [0, 2, 3]]]
            elif block.type not in ("vertex", "line"):
                raise ValueError(f"{path} has {block.type} cells; a TriangleMesh takes triangles (and quads).")
        if not faces:
            raise ValueError(f"{path} has no triangles.")
        return cls(np.asarray(m.points, float)[:, :3], np.concatenate(faces), **kw)

    @classmethod
    def box(cls, lower, upper, **kw):
        """The closed surface of the box [lower, upper], two triangles a side (spheres inside)."""
        lo, hi = np.asarray(lower, float), np.asarray(upper, float)
        corners = np.array([[(hi if (k >> i) & 1 else lo)[i] for i in range(3)] for k in range(8)])
        quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
        faces = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
        return cls(corners, np.array(faces), **kw)

    # ---- the Wall protocol ----------------------------------------------------

    @property
    def reference(self):
        # the origin: c - a is then computed from the centre and the vertex as given (a face of a box of
        # triangles is the plane through its vertices to the last bit, and exact far from the origin)
        return np.zeros(3)

    @property
    def columns(self):
        return self._grid["table"].shape[1]

    moving_columns = True  # a column's triangle depends on the sphere's cell: the history follows its facet

    def gap(self, r: Vec3):
        """The nearest kept touch's (normal, distance)."""
        return self.nearest_column(r)

    def for_spheres(self, largest_radius):
        if self.reach is None:
            return dataclasses.replace(self, reach=float(largest_radius))
        if self.reach < largest_radius:
            raise ValueError(f"a TriangleMesh with reach = {self.reach:g}, less than the largest sphere radius "
                             f"{largest_radius:g}, would miss triangles a sphere touches; give reach >= "
                             f"{largest_radius:g}, or None (the largest radius).")
        return self

    def columns_gap(self, r: Vec3):
        normal, distance, _ = self._contacts(r)
        k = distance.shape[-1]
        inverse = [0.0] * k  # flat triangles: R_eff = R_i (an edge or a vertex too)
        return [Vec3(*(a[:, j] for a in normal)) for j in range(k)], [distance[:, j] for j in range(k)], inverse

    def columns_block(self, r: Vec3):
        normal, distance, _ = self._contacts(r)
        normal, distance = _stored((normal, distance))
        return normal, distance, jnp.zeros_like(distance)  # flat triangles: R_eff = R_i (an edge, a vertex too)

    def column_keys(self, r: Vec3):
        """(N, columns) int32: the flat facet of each column's triangle (-1 for an empty column), the key a
        contact's history follows."""
        xp = _xp(r.x)
        tri = self._candidates(xp.stack([r.x, r.y, r.z], axis=-1), xp)
        facet = xp.asarray(np.append(self._topology["facet"], -1).astype(np.int32))
        return xp.take(facet, tri, axis=0)

    @property
    def curvature_radius(self):
        return None

    def surface_mesh(self, center, half):
        f = self.faces
        return np.array(self.vertices), np.concatenate([f, f[:, 2:]], axis=1)  # triangles as quads (d = c)

    def describe(self):
        digest = hashlib.sha1(self.vertices.tobytes() + self.faces.tobytes()).hexdigest()[:16]
        motion = None if self.motion is None else self.motion.describe()
        return (f"mesh(V={len(self.vertices)}, F={len(self.faces)}, sha1={digest}, reach={self.reach!r}, "
                f"cell={self.cell!r}, species={self.species}, motion={motion})")

    # ---- topology: edges, neighbours, flat facets (numpy, once) ---------------

    @functools.cached_property
    def _topology(self):
        v, f = self.vertices, self.faces
        nf, nv = len(f), len(v)
        ends = np.stack([f, np.roll(f, -1, axis=1)], axis=-1)  # (F, 3, 2): edge j runs from vertex j to j+1
        lo, hi = ends.min(axis=-1), ends.max(axis=-1)
        edge_keys, edge_of, counts = np.unique(lo * nv + hi, return_inverse=True, return_counts=True)
        edge_of = edge_of.reshape(nf, 3)
        if np.any(counts > 2):
            e = int(np.argmax(counts > 2))
            raise ValueError(f"TriangleMesh edge between vertices {edge_keys[e] // nv} and {edge_keys[e] % nv} "
                             f"belongs to {counts[e]} triangles; give a manifold surface (each edge in one or two "
                             "triangles), e.g. split the mesh into several walls.")
        n_edges = len(edge_keys)

        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        normal = np.cross(b - a, c - a)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        start = v[ends[..., 0]]  # (F, 3, 3): the edge's first vertex
        out = np.cross(v[ends[..., 1]] - start, normal[:, None, :])  # in the plane, out of the triangle
        out /= np.linalg.norm(out, axis=-1, keepdims=True)
        # the other (triangle, local edge) across each edge, -1 on the boundary
        slot = np.arange(nf * 3)
        order = np.argsort(edge_of.ravel(), kind="stable")
        first = np.full(n_edges, -1)
        second = np.full(n_edges, -1)
        sorted_edges = edge_of.ravel()[order]
        starts = np.searchsorted(sorted_edges, np.arange(n_edges))
        first[:] = order[starts]
        two = counts == 2
        second[two] = order[starts[two] + 1]
        across = np.where(first[edge_of.ravel()] == slot, second[edge_of.ravel()], first[edge_of.ravel()])
        across = np.where(counts[edge_of.ravel()] == 2, across, -1).reshape(nf, 3)
        # coplanar neighbours: parallel normals, the other triangle on the far side of the edge
        tri_across = np.where(across >= 0, across // 3, 0)
        third = v[f[tri_across, (across % 3 + 2) % 3]]  # the neighbour's vertex off the shared edge
        beyond = np.einsum("fjk,fjk->fj", out, third - start) > 0
        parallel = 1.0 - np.abs(np.einsum("fk,fjk->fj", normal, normal[tri_across])) < FLAT
        flat = (across >= 0) & parallel & beyond
        # the side of each edge a centre is on, sigma = o . (c - a) <= tol: a flat edge's tolerance lets both
        # triangles claim a centre near it (roundoff would otherwise let neither, or both, at a vertex), and
        # a flat facet keeps one face touch (the lowest triangle's)
        longest = np.linalg.norm(np.stack([b - a, c - b, a - c], axis=1), axis=-1).max(axis=1)
        # the same on both sides of an edge (times 256 roundoffs of the run's dtype)
        tolerance = np.where(flat, np.maximum(longest[:, None], longest[tri_across]), 0.0)
        # flat facets: connected components of triangles joined by flat edges
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        tf, jf = np.nonzero(flat)
        graph = coo_matrix((np.ones(len(tf)), (tf, tri_across[tf, jf])), shape=(nf, nf))
        facet = connected_components(graph, directed=False)[1]
        return dict(normal=normal, edge_of=edge_of, across=across, side_out=out, tolerance=tolerance, facet=facet,
                    n_edges=n_edges)

    # ---- the candidate grid (numpy, once) -------------------------------------

    @functools.cached_property
    def _grid(self):
        if self.reach is None:
            raise ValueError("TriangleMesh reach is None: put the mesh in a Scene (which sets it to the largest "
                             "sphere radius), or give reach=.")
        v, f = self.vertices, self.faces
        reach = self.reach
        lo, hi = v.min(axis=0) - reach, v.max(axis=0) + reach
        h = self.cell or 0.5 * reach  # fewer candidates than at `reach` (10 against 14 on a floor), 2.8x faster
        while np.prod(np.ceil((hi - lo) / h)) > MAX_CELLS:
            h *= 1.25
        dims = np.maximum(np.ceil((hi - lo) / h).astype(np.int64), 1)
        tri = v[f]  # (F, 3, 3)
        i0 = np.clip(np.floor((tri.min(axis=1) - reach - lo) / h).astype(np.int64), 0, dims - 1)
        i1 = np.clip(np.floor((tri.max(axis=1) + reach - lo) / h).astype(np.int64), 0, dims - 1)
        span = i1 - i0 + 1
        count = span.prod(axis=1)
        # the cells whose centre is within reach + half a cell's diagonal of the triangle (its bounding box
        # grown by reach holds them), a few thousand triangles at a time
        owners, cells_ijk, top = [], [], self._topology
        ends = np.searchsorted(np.cumsum(count), np.arange(1, count.sum() // 200_000 + 2) * 200_000)
        for start, stop in zip(np.concatenate([[0], ends[:-1] + 1]), np.minimum(ends + 1, len(f))):
            if start >= stop:
                continue
            part = np.arange(start, stop)
            owner = np.repeat(part, count[part])
            offset = np.arange(len(owner)) - np.repeat(np.cumsum(count[part]) - count[part], count[part])
            sy, sz = span[owner, 1], span[owner, 2]
            ijk = i0[owner] + np.stack([offset // (sy * sz), (offset // sz) % sy, offset % sz], axis=1)
            centre = lo + (ijk + 0.5) * h
            near = _point_triangle_distance(centre, tri[owner], top["normal"][owner], top["side_out"][owner]) \
                <= reach + 0.87 * h
            owners.append(owner[near])
            cells_ijk.append(ijk[near])
        owner, ijk = np.concatenate(owners), np.concatenate(cells_ijk)
        cell = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        order = np.lexsort((owner, cell))
        cell, owner = cell[order], owner[order]
        cells, first, per = np.unique(cell, return_index=True, return_counts=True)
        width = max(int(per.max()) if per.size else 1, 1)
        table = np.full((len(cells) + 1, width), len(f), np.int32)  # the last row: no candidates
        row = np.repeat(np.arange(len(cells)), per)
        table[row, np.arange(len(cell)) - first[row]] = owner
        cell_row = np.full(int(dims.prod()), len(cells), np.int32)
        cell_row[cells] = np.arange(len(cells))
        return dict(lo=lo, h=h, dims=dims, table=table, cell_row=cell_row)

    def _candidates(self, c, xp):
        """(N, K) triangle indices (F for an empty column) of centres c (N, 3) in the still frame."""
        g = self._grid
        dims = g["dims"]
        if xp is jnp:
            c = jax.lax.stop_gradient(c)
        ijk = xp.floor((c - xp.asarray(g["lo"], c.dtype)) / g["h"])
        inside = xp.all((ijk >= 0) & (ijk < xp.asarray(dims, c.dtype)), axis=-1)
        ijk = xp.where(inside[..., None], ijk, 0).astype(np.int32)
        cell = (ijk[..., 0] * int(dims[1]) + ijk[..., 1]) * int(dims[2]) + ijk[..., 2]
        cell_row = xp.asarray(g["cell_row"])
        row = xp.where(inside, xp.take(cell_row, cell, axis=0), len(g["table"]) - 1)
        return xp.take(xp.asarray(g["table"]), row, axis=0)

    # ---- the contacts ----------------------------------------------------------

    @functools.cached_property
    def _tables(self):
        """Per-triangle rows gathered once per candidate (a padding row last, for empty columns): floats
        (F + 1, 34): normal, the three vertices, the in-plane outward normals of the three edges, their
        tolerances, the outward normals of the neighbours across them; ints (F + 1, 10): the vertex ids, the
        edge ids, the flat facet, whether each edge has a neighbour."""
        top, v, f = self._topology, self.vertices, self.faces
        nf = len(f)
        across = top["across"]
        # the outward normal of the neighbour across each edge (the triangle's own on the boundary: unused)
        nb_out = np.where((across >= 0)[..., None], top["side_out"][across // 3, across % 3], top["side_out"])
        floats = np.concatenate([top["normal"], v[f].reshape(nf, 9), top["side_out"].reshape(nf, 9),
                                 top["tolerance"], nb_out.reshape(nf, 9)], axis=1)
        ints = np.concatenate([f, top["edge_of"], top["facet"][:, None], across >= 0], axis=1)
        pad = np.concatenate([np.full(3, len(v)), np.full(3, top["n_edges"]), [-1], np.zeros(3)])
        return (np.concatenate([floats, np.zeros((1, floats.shape[1]))]),
                np.concatenate([ints, pad[None]]).astype(np.int32))

    def _contacts(self, r: Vec3):
        """(normal: Vec3 of (N, K), distance (N, K), kept (N, K)) of centres r = x (the still frame) against
        each candidate triangle; dropped and empty columns sit far away.

        A touch of one triangle is judged against the sphere's other candidates, which hold every triangle
        that shares an edge or a vertex with it wherever the touch is within reach: its neighbour across an
        edge claiming the centre drops an edge touch, and an edge out of a vertex leading nearer drops a
        vertex touch. Per component on (N, K) arrays (as `Vec3`)."""
        xp = _xp(r.x)
        dtype = r.x.dtype
        nf, n_edges, n_vertices = len(self.faces), self._topology["n_edges"], len(self.vertices)
        floats, ints = self._tables
        tri = self._candidates(xp.stack([r.x, r.y, r.z], axis=-1), xp)  # (N, K)
        valid = tri < nf
        rows = xp.take(xp.asarray(floats, dtype), tri, axis=0)  # (N, K, 25)
        info = xp.take(xp.asarray(ints), tri, axis=0)  # (N, K, 7)
        if xp is jnp:
            rows, info = _stored((rows, info))
        col = lambda i: rows[..., i]  # noqa: E731
        vec = lambda i: Vec3(col(i), col(i + 1), col(i + 2))  # noqa: E731
        c = Vec3(r.x[:, None], r.y[:, None], r.z[:, None])  # (N, 1) each
        eps = 256 * float(np.finfo(dtype).eps)
        n, corner, ids = vec(0), [vec(3 + 3 * i) for i in range(3)], [info[..., i] for i in range(3)]

        # the face: the signed distance from the plane through the first vertex, (c - a) . n term by term
        delta = dot(c - corner[0], n)
        # each edge from its lower vertex (by index) to its higher one: the same arithmetic in both
        # triangles that share it; the side of it the centre is on, o . (c - p0) <= tolerance (a flat edge's
        # tolerance lets both triangles claim a centre near it, and its facet keeps one face touch)
        leads, above, nearest = [], [], None
        for e in range(3):
            a, b = corner[e], corner[(e + 1) % 3]
            first = ids[e] < ids[(e + 1) % 3]
            p0, p1 = _where(first, a, b, xp), _where(first, b, a, xp)
            lo, hi = xp.where(first, ids[e], ids[(e + 1) % 3]), xp.where(first, ids[(e + 1) % 3], ids[e])
            w = c - p0
            tol = col(21 + e) * eps
            above.append(dot(w, vec(12 + 3 * e)) <= tol)
            # the neighbour across claims the centre: computed as it computes it (the same p0, o', tolerance)
            claimed = info[..., 7 + e].astype(bool) & (dot(w, vec(24 + 3 * e)) <= tol)
            q, s_num, length2 = _edge_point(c, p0, p1, xp)
            # the vertices this edge leads nearer from (-1: neither), for the vertex touches of the others
            leads += [xp.where(s_num > 0, lo, -1), xp.where(s_num < length2, hi, -1)]
            to = c - q
            here = (dot(to, to), q, s_num, length2, info[..., 3 + e], lo, hi, claimed)
            nearest = here if nearest is None else tuple(_where(here[0] < nearest[0], a_, b_, xp)
                                                         for a_, b_ in zip(here, nearest))
        if xp is jnp:
            above, leads, nearest = _stored((above, leads, nearest))
        face = above[0] & above[1] & above[2]
        d2_edge, q, s_j, l2_j, edge, lo, hi, claimed = nearest
        d_edge = safe_sqrt(d2_edge)
        interior = (s_j > 0) & (s_j < l2_j)
        vertex = xp.where(s_j <= 0, lo, hi)  # (N, K)

        # a vertex touch: dropped where an edge out of the vertex, in any candidate, leads nearer; the
        # candidates' leads sorted (stored once: a fused compare would recompute them for every column)
        leads = xp.where(xp.repeat(valid, 6, axis=-1), xp.stack(leads, axis=-1).reshape(valid.shape[0], -1), -1)
        leads = xp.sort(leads, axis=-1)  # (N, 6 K)
        nearer = xp.any(leads[:, None, :] == vertex[..., None], axis=-1)
        kept = valid & (face | (~face & interior & ~claimed) | (~face & ~interior & ~nearer))
        # an edge or a vertex shared by several candidates counts once, and a flat facet's face once (the first
        # column: the lowest triangle): the first of equal keys in a stable sort
        k = tri.shape[1]
        feature = xp.where(face, n_edges + n_vertices + 1 + info[..., 6], xp.where(interior, edge, n_edges + vertex))
        column = np.arange(k, dtype=np.int32)
        ordered = xp.sort(xp.where(kept, feature, -1 - column) * k + column, axis=-1)  # (key, column) pairs
        key, at = ordered // k, ordered % k  # floor division: the columns' order among equal keys
        first = xp.concatenate([xp.ones_like(key[:, :1], dtype=bool), key[:, 1:] != key[:, :-1]], axis=-1)
        kept = kept & xp.any((at[:, None, :] == column[:, None]) & first[:, None, :], axis=-1)

        up = xp.where(delta < 0, -1.0, 1.0).astype(dtype)
        to = c - q
        inv = 1.0 / (d_edge + (d_edge == 0))
        normal = Vec3(*(xp.where(face, nk * up, tk * inv) for nk, tk in zip(n, to)))
        distance = xp.where(face, xp.abs(delta), d_edge)
        far = 1e3 * (1.0 + float(np.abs(self.vertices).max()))
        distance = xp.where(kept, distance, far)
        return normal, distance, kept


def _xp(a):
    return np if isinstance(a, (np.ndarray, np.generic)) else jnp  # numpy for host-side checks


def _stored(values):
    """values, computed once and stored: XLA's CPU fusion would otherwise copy the whole chain that makes
    them into every loop that reads them (the contact law's many). A conditional on a runtime value keeps
    them apart (under vmap it becomes a select, and they fuse again)."""
    leaves = jax.tree_util.tree_leaves(values)
    keep = jnp.isfinite(leaves[0].ravel()[0])
    lost = lambda a: jnp.full_like(a, jnp.nan if jnp.issubdtype(a.dtype, jnp.floating) else -1)  # noqa: E731
    return jax.lax.cond(keep, lambda v: v, lambda v: jax.tree_util.tree_map(lost, v), values)


def _point_triangle_distance(p, corners, normal, out):
    """Distances (P,) from points p (P, 3) to triangles (numpy): corners (P, 3, 3), unit normals (P, 3), the
    edges' in-plane outward normals (P, 3, 3): the face's foot point where it lies on the face, else the
    nearest of the three edges' nearest points."""
    dot = lambda a, b: np.einsum("...k,...k->...", a, b)  # noqa: E731
    rel = p[:, None, :] - corners  # (P, 3, 3): from each corner (edge j starts at corner j)
    on = np.all(dot(rel, out) <= 0, axis=1)
    best = np.where(on, np.abs(dot(rel[:, 0], normal)), np.inf)
    e = np.roll(corners, -1, axis=1) - corners
    s = np.clip(dot(rel, e) / dot(e, e), 0.0, 1.0)
    return np.minimum(best, np.sqrt(dot(rel - s[..., None] * e, rel - s[..., None] * e)).min(axis=1))


def _where(mask, a, b, xp):
    if isinstance(a, Vec3):
        return Vec3(*(xp.where(mask, ai, bi) for ai, bi in zip(a, b)))
    return xp.where(mask, a, b)


def _edge_point(c: Vec3, p0: Vec3, p1: Vec3, xp):
    """The point of the segment p0 p1 nearest c, with s_num = (c - p0) . (p1 - p0) and |p1 - p0|^2 (the nearest
    point is p0 for s_num <= 0 and p1 for s_num >= |p1 - p0|^2)."""
    e = p1 - p0
    s_num = dot(c - p0, e)
    length2 = dot(e, e)
    s = xp.clip(s_num / xp.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    inner = p0 + e * s
    q = Vec3(*(xp.where(s_num <= 0, a, xp.where(s_num >= length2, b, m)) for a, b, m in zip(p0, p1, inner)))
    return q, s_num, length2
