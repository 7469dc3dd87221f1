"""Triangle-mesh walls (jaxrot.walls.TriangleMesh): exact distances, each touch counted once, coplanar
triangles that feel like one plane, a box of triangles that is the box of planes, files and refusals."""

import math

import jax
import jax.numpy as jnp
import meshio
import numpy as np
import pytest

import jaxrot
from jaxrot import config, io, walls
from jaxrot.vector import Vec3
from jaxrot.walls import Plane, Rigid, TriangleMesh

HISTORY = "hooke 1e5 20 tangential linear_history 5e4 0.5 0.5 damping velocity"


def _closest(points, a, b, c):
    """The points' nearest points on the triangle abc (Ericson, Real-Time Collision Detection 5.1.5), numpy."""
    ab, ac = b - a, c - a
    ap, bp, cp = points - a, points - b, points - c
    d1, d2, d3, d4, d5, d6 = ap @ ab, ap @ ac, bp @ ab, bp @ ac, cp @ ab, cp @ ac
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = 1.0 / (va + vb + vc)
        cases = [
            (d1 <= 0) & (d2 <= 0), (d3 >= 0) & (d4 <= d3), (d6 >= 0) & (d5 <= d6),
            (vc <= 0) & (d1 >= 0) & (d3 <= 0), (vb <= 0) & (d2 >= 0) & (d6 <= 0),
            (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)]
        values = [a + 0 * points, b + 0 * points, c + 0 * points, a + (d1 / (d1 - d3))[:, None] * ab,
                  a + (d2 / (d2 - d6))[:, None] * ac,
                  b + ((d4 - d3) / ((d4 - d3) + (d5 - d6)))[:, None] * (c - b)]
        q = a + (vb * den)[:, None] * ab + (vc * den)[:, None] * ac
    for case, value in zip(cases[::-1], values[::-1]):
        q = np.where(case[:, None], value, q)
    return q


def _distance(mesh, points):
    """The exact distance from each point to the mesh: the nearest of every triangle's nearest points."""
    v = mesh.vertices
    return np.min([np.linalg.norm(points - _closest(points, *v[f]), axis=1) for f in mesh.faces], axis=0)


def _icosahedron(radius=2.0, centre=(0.3, -0.2, 0.1)):
    g = (1 + math.sqrt(5)) / 2
    v = np.array([(-1, g, 0), (1, g, 0), (-1, -g, 0), (1, -g, 0), (0, -1, g), (0, 1, g), (0, -1, -g), (0, 1, -g),
                  (g, 0, -1), (g, 0, 1), (-g, 0, -1), (-g, 0, 1)], float)
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6),
         (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10),
         (8, 6, 7), (9, 8, 1)]
    turn = np.linalg.qr(np.random.default_rng(5).normal(size=(3, 3)))[0]  # a general orientation
    return radius * v / np.linalg.norm(v[0]) @ turn.T + np.asarray(centre), np.array(f)


def _sheet(n, tilt, shift):
    """A square n x n grid of unit squares, split into triangles with alternating diagonals (vertices where
    4 and 8 triangles meet), tilted by `tilt` about x and moved by `shift`; and its normal."""
    g = np.stack(np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0), indexing="ij"), -1).reshape(-1, 2) - n / 2
    v = np.concatenate([g, np.zeros((len(g), 1))], 1)
    f = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1
            f += [(a, b, c), (a, c, d)] if (i + j) % 2 else [(a, b, d), (b, c, d)]
    turn = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    return v @ turn.T + np.asarray(shift), np.array(f), turn


def _touches(mesh, points):
    _, distance, kept = mesh._contacts(Vec3(*np.asarray(points, float).T))
    return np.where(kept, distance, np.inf)


def test_each_touch_is_the_exact_distance_and_counts_once():
    """Against the exact nearest point of every triangle (Ericson): outside a convex body (a box of 12
    triangles, a turned icosahedron) a sphere within reach touches once, at the exact distance, wherever its
    nearest point is (a face, an edge, a vertex: random points and points straight out of every vertex and
    edge); inside, it touches each face whose foot point is on the face (the box: the planes, to the last
    bit); over a tilted sheet of 32 triangles it touches once at the plane's distance, on and off the shared
    edges and vertices (where 4 and 8 triangles meet). The jitted path gives the host path's numbers."""
    rng = np.random.default_rng(0)
    reach = 0.5
    box = TriangleMesh.box([0, 0, 0], [2, 3, 4], reach=reach)
    ico = TriangleMesh(*_icosahedron(), reach=reach)
    for mesh in (box, ico):
        v = mesh.vertices
        lo, hi = v.min(axis=0) - reach, v.max(axis=0) + reach
        points = [rng.uniform(lo, hi, (3000, 3))]
        centre = v.mean(axis=0)
        for i, j in {tuple(sorted(e)) for f in mesh.faces for e in zip(f, np.roll(f, -1))}:  # out of each edge
            mid = 0.5 * (v[i] + v[j])
            points.append(mid + 0.3 * (mid - centre) / np.linalg.norm(mid - centre))
        points.append(v + 0.3 * (v - centre) / np.linalg.norm(v - centre, axis=1, keepdims=True))  # each vertex
        p = np.concatenate([np.atleast_2d(a) for a in points])
        exact = _distance(mesh, p)
        d = _touches(mesh, p)
        inside = np.all([(p - v[f[0]]) @ np.cross(v[f[1]] - v[f[0]], v[f[2]] - v[f[0]]) * np.sign(
            (centre - v[f[0]]) @ np.cross(v[f[1]] - v[f[0]], v[f[2]] - v[f[0]])) > 0 for f in mesh.faces], axis=0)
        near = exact < reach - 1e-9
        out = near & ~inside
        assert out.sum() > 500
        assert np.all((d < reach).sum(axis=1)[out] == 1)  # measured: exactly one everywhere
        assert np.max(np.abs(d.min(axis=1) - exact)[out]) < 1e-14  # measured 5.6e-17 (box), 2.2e-16
        # inside: the faces whose foot point lies on them, at their plane's distance
        foot = []
        for f in mesh.faces:
            a, b, c = v[f]
            n = np.cross(b - a, c - a)
            n /= np.linalg.norm(n)
            h = (p - a) @ n
            q = p - h[:, None] * n
            on = np.all([np.cross(y - x, q - x) @ n >= 0 for x, y in ((a, b), (b, c), (c, a))], axis=0)
            foot.append(np.where(on & (np.abs(h) < reach), np.abs(h), np.inf))
        within = lambda a: np.sort(np.where(a < reach, a, 9.0), axis=1)[:, :3]  # noqa: E731  (the nearest 3)
        foot, mine = within(np.stack(foot, 1)), within(d)
        both = inside & (foot[:, 0] < reach)
        assert both.sum() > 300
        np.testing.assert_allclose(mine[both], foot[both], rtol=0, atol=1e-14)
    # the box's inside is its six planes to the last bit
    p = rng.uniform([0.1, 0.1, 0.1], [1.9, 2.9, 3.9], (2000, 3))
    planes = np.concatenate([p, [2, 3, 4] - p], axis=1)
    assert np.array_equal(np.sort(np.where(planes < reach, planes, 9), axis=1),
                          np.sort(np.where(_touches(box, p) < reach, _touches(box, p), 9), axis=1)[:, :6])

    v, f, turn = _sheet(4, 0.3, (0.1, 0.2, 0.3))
    sheet = TriangleMesh(v, f, reach=reach)
    uv = np.concatenate([rng.uniform(-1.5, 1.5, (2000, 2)),
                         [(i + 0.5, j) for i in range(-2, 2) for j in range(-1, 2)],  # edge midpoints
                         [(i, j + 0.5) for i in range(-1, 2) for j in range(-2, 2)],
                         [(i + 0.5, j + 0.5) for i in range(-2, 2) for j in range(-2, 2)],  # the diagonals
                         [(i, j) for i in range(-1, 2) for j in range(-1, 2)]])  # the inner vertices
    h = rng.uniform(-0.45, 0.45, len(uv))
    p = np.concatenate([uv, h[:, None]], 1) @ turn.T + [0.1, 0.2, 0.3]
    d = _touches(sheet, p)
    assert np.all((d < reach).sum(axis=1) == 1)
    assert np.max(np.abs(d.min(axis=1) - np.abs((p - v[0]) @ turn[:, 2]))) < 1e-14  # measured 2.8e-16

    jitted = jax.jit(lambda x: sheet._contacts(Vec3(x[:, 0], x[:, 1], x[:, 2]))[1])
    np.testing.assert_allclose(np.asarray(jitted(jnp.asarray(p))), sheet._contacts(Vec3(*p.T))[1], rtol=0,
                               atol=1e-14)


def _one_sphere(wall, law, params_dt=5e-5):
    return jaxrot.Scene(np.full(1, 0.5), np.ones(1), walls=[wall], gravity=(0, 0, -9.81), dt=params_dt, law=law)


@pytest.mark.slow  # CI's budget (24 s): the still box of triangles (history across facets and cells) stays in CI
def test_rolling_across_coplanar_triangles_is_rolling_on_a_plane():
    """A sphere rolling on a tilted sheet of 72 triangles that slides in its own plane (a conveyor: the
    moving-wall path; the box below takes the still one), across the triangles' edges and the mesh's grid
    cells, with a history law (its tangential spring), follows a sphere on the analytic plane to roundoff:
    the plane 10 below the sheet in the same scene (out of each other's reach), the second sphere started
    10 below the first. The spring follows the contact from triangle to triangle and cell to cell
    (`walls.remap_history`; without it the runs part by 2e-5)."""
    law, params = jaxrot.laws.from_lammps(HISTORY)
    v, f, turn = _sheet(6, 0.3, (0.1, 0.2, 0.3))
    normal, below = turn[:, 2], -10.0 * turn[:, 2]
    conveyor = Rigid(velocity=0.3 * turn[:, 0])
    sheet, plane = TriangleMesh(v, f, motion=conveyor), Plane(v[0] + below, normal, motion=conveyor)
    scene = jaxrot.Scene(np.full(2, 0.5), np.ones(2), walls=[sheet, plane], gravity=(0, 0, -9.81), dt=5e-5,
                         law=law)
    x0 = np.array([0.1, 0.2, 0.3]) + turn @ np.array([-1.1, 0.85, 0.5 - 1e-4])
    v0 = turn @ np.array([1.0, 0.8, 0.0])
    end = jaxrot.run(scene, scene.init(np.stack([x0, x0 + below]), np.stack([v0, v0]), params=params), params, 6000)
    mesh = TriangleMesh(v, f, reach=0.5)
    here = [mesh._candidates(x, np)[0][_touches(mesh, x)[0] < 0.5] for x in (x0[None], np.asarray(end.x[:1]))]
    assert len(here[0]) == len(here[1]) == 1 and here[0] != here[1]  # on another triangle (and cell) now
    x, vel, omega = (np.asarray(a) for a in (end.x, end.v, end.omega))
    # measured 3.8e-14, 6.6e-13, 4.1e-14 (the plane's shift by 10 changes the roundoff)
    assert np.max(np.abs(x[0] - x[1] + below)) < 1e-12
    assert np.max(np.abs(vel[0] - vel[1])) < 1e-10 and np.max(np.abs(omega[0] - omega[1])) < 1e-10


def test_a_box_of_triangles_is_the_box_of_planes():
    """216 spheres thrown about in a closed box under gravity with Hertz-Mindlin (history: a contact moving
    across a face's diagonal or between grid cells keeps its spring), bouncing off and sliding on the walls
    and settling into its corners: the box of 12 triangles gives the box of six planes to the last bit over
    2000 steps (a touch of one or two faces has the same arithmetic as the planes')."""
    law, params = jaxrot.laws.from_lammps("hertz/material 1e6 0.3 0.3 tangential mindlin NULL 1.0 0.5 damping tsuji")
    rng = np.random.default_rng(3)
    n = 216
    lattice = np.stack(np.meshgrid(*[np.arange(6)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x0 = 0.56 + 1.1 * lattice + rng.uniform(-0.04, 0.04, (n, 3))
    v0 = rng.normal(0, 0.5, (n, 3))
    lo, hi = np.zeros(3), np.array([6.62, 6.62, 9.0])
    out = []
    for walls_ in (jaxrot.box_walls(lo, hi), [TriangleMesh.box(lo, hi)]):
        scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), walls=walls_, gravity=(0, 0, -9.81), dt=2e-4, law=law)
        out.append(jaxrot.run(scene, scene.init(x0, v0, params=params), params, 2000))
    x = np.asarray(out[0].x)
    touching = (np.minimum(x - lo, hi - x) < 0.5).sum(axis=1)
    assert np.sum(touching >= 1) > 30 and np.sum(touching >= 2) > 0  # on the floor, and in its edges
    for name in ("x", "v", "omega"):
        assert np.array_equal(np.asarray(getattr(out[0], name)), np.asarray(getattr(out[1], name)))


def test_gradients_of_mesh_touches_equal_finite_differences():
    """Over a roof's convex ridge (two sheets meeting at 160 degrees) and around its open corner, where a
    sphere's nearest point is a face, the ridge's edge or a corner vertex: the gradient of its touches'
    distance by AD is the unit normal, and equals a central finite difference (converged: h = 1e-6, away from
    the features' borders); a centre exactly above the ridge gets finite gradients; vmap equals the loop."""
    t = math.tan(math.radians(10))
    v = np.array([[-2, -2, 0], [2, -2, 0], [2, 0, 2 * t], [-2, 0, 2 * t], [2, 2, 0], [-2, 2, 0]], float)
    roof = TriangleMesh(v, np.array([[0, 1, 2], [0, 2, 3], [3, 2, 4], [3, 4, 5]]), reach=0.5)
    points = np.array([[0.3, -0.8, 0.7], [0.4, 0.05, 0.75], [-0.2, 0.02, 0.7],  # faces; the ridge's edge
                       [2.2, -0.03, 0.6], [2.25, -1.0, 0.3]])  # the ridge's end vertex; the rim's edge

    @jax.jit
    def touches(x):
        _, distance, kept = roof._contacts(Vec3(x[:, 0], x[:, 1], x[:, 2]))
        return jnp.sum(jnp.where(kept, distance, 0.0), axis=1)

    x = jnp.asarray(points)
    d = np.asarray(touches(x))
    assert np.all((d > 0.2) & (d < 0.5))
    ad = np.asarray(jax.jit(jax.jacfwd(touches))(x)).sum(axis=1)  # (N, 3): each touch's own gradient
    np.testing.assert_allclose(np.linalg.norm(ad, axis=1), 1.0, atol=1e-12)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (np.asarray(touches(x + e)) - np.asarray(touches(x - e))) / (2 * h)
        np.testing.assert_allclose(ad[:, k], fd, atol=1e-8)  # measured below 1e-9
    ridge = jnp.asarray([[0.0, 0.0, 2 * t + 0.3]])
    assert np.all(np.isfinite(np.asarray(jax.grad(lambda y: touches(y).sum())(ridge))))
    batch = jnp.stack([x, x + 0.01])  # vmap = loop
    np.testing.assert_array_equal(np.asarray(jax.vmap(touches)(batch)), np.stack([touches(b) for b in batch]))


def test_meshes_from_files_in_scene_files_and_refusals(tmp_path):
    """A box written as STL and as OBJ loads back as the same surface (STL's repeated vertices merged); a scene
    file's [[meshes]] builds it; trajectories draw it; bad meshes are refused with what to change."""
    box = TriangleMesh.box([0, 0, 0], [4, 4, 6], reach=0.5)
    p = np.random.default_rng(1).uniform(0.1, 3.9, (500, 3)) * [1, 1, 1.5]
    for name in ("box.stl", "box.obj"):
        meshio.write(tmp_path / name, meshio.Mesh(box.vertices[box.faces].reshape(-1, 3),
                                                  [("triangle", np.arange(36).reshape(12, 3))]),
                     **({"binary": True} if name.endswith("stl") else {}))
        loaded = TriangleMesh.load(tmp_path / name, reach=0.5)
        assert len(loaded.vertices) == 8 and len(loaded.faces) == 12
        np.testing.assert_allclose(np.sort(_touches(loaded, p), axis=1), np.sort(_touches(box, p), axis=1),
                                   rtol=0, atol=1e-6 if name.endswith("stl") else 1e-14)  # STL holds float32

    v, f, _ = _sheet(4, 0.3, (3.0, 3.0, 2.0))  # a tilted sheet inside the box, as an obstacle
    meshio.write(tmp_path / "sheet.obj", meshio.Mesh(v, [("triangle", f)]))
    (tmp_path / "scene.toml").write_text("""
gravity = [0.0, 0.0, -9.81]
[time]
dt = 1e-4
steps = 200
[spheres]
count = 20
radius = 0.5
[[meshes]]
file = "sheet.obj"
[box]
lower = [0.0, 0.0, 0.0]
upper = [6.0, 6.0, 8.0]
open_top = true
[contact]
restitution = 0.5
contact_time = 0.01
""")
    scene, x, v, params = config.build(config.load(tmp_path / "scene.toml"), tmp_path)
    mesh = scene.walls[-1]
    assert isinstance(mesh, TriangleMesh) and mesh.reach == 0.5 and len(mesh.faces) == 32
    assert np.all(mesh.distance(np.asarray(x)) >= 0.5)  # the lattice left room round the sheet
    state = scene.init(x, v, params=params)
    assert np.all(np.isfinite(np.asarray(state.force)))
    io.write_walls(tmp_path / "walls.vtu", scene, np.asarray(x))
    assert meshio.read(tmp_path / "walls.vtu").points.shape[0] >= 25

    with pytest.raises(config.ConfigError, match="no such file"):
        bad = config.load(tmp_path / "scene.toml").model_copy()
        bad.meshes[0].file = "missing.stl"
        config.build(bad, tmp_path)
    v, f = box.vertices, box.faces
    with pytest.raises(ValueError, match="belongs to 3 triangles"):
        TriangleMesh(np.concatenate([v, [[9.0, 9.0, 9.0]]]), np.concatenate([f, [[0, 1, 8]]]))
    with pytest.raises(ValueError, match="degenerate"):
        TriangleMesh(v, np.concatenate([f, [[0, 0, 1]]]))
    with pytest.raises(ValueError, match="same triangle twice"):
        TriangleMesh(v, np.concatenate([f, f[:1, ::-1]]))
    with pytest.raises(ValueError, match="index vertices"):
        TriangleMesh(v, f + 1)
    with pytest.raises(ValueError, match=r"\(V, 3\)"):
        TriangleMesh(v[:, :2], f)
    with pytest.raises(ValueError, match="reach = 0.3, less than the largest"):
        jaxrot.Scene(np.full(1, 0.5), np.ones(1), walls=[TriangleMesh(v, f, reach=0.3)], dt=1e-4)
    with pytest.raises(ValueError, match="put the mesh in a Scene"):
        TriangleMesh(v, f).distance(p)
    meshio.write(tmp_path / "tet.vtu", meshio.Mesh(v[:4], [("tetra", np.array([[0, 1, 2, 3]]))]))
    with pytest.raises(ValueError, match="tetra cells"):
        TriangleMesh.load(tmp_path / "tet.vtu")
    # a moving mesh turns about its centroid unless told otherwise
    assert np.allclose(TriangleMesh(v, f, motion=Rigid(angular_velocity=(0, 0, 1))).motion.center, [2, 2, 3])
    assert walls.REGISTRY["mesh"] is TriangleMesh
