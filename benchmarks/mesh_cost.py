"""What a triangle-mesh wall costs: building its candidate grid, and the contacts per step, against the
number of triangles and against an analytic plane.

    python benchmarks/mesh_cost.py [--spheres 4096] [--rounds 5] [--quick]

The meshes are wavy floors z = 0.2 sin(x / 2) sin(y / 2) over L x L, split into triangles of legs h = 1
(two per unit square; the spheres' diameter is 1, so each sphere sees a fixed number of candidates
whatever the mesh's size): L = 32, 100, 224 give 2048, 20000 and 100352 triangles. N spheres of radius
0.5 sit on each floor, touching it, at random places. Timed: `jaxrot.walls.surfaces` (the contacts'
geometry: candidates, face/edge/vertex, ownership) and `total_forces` of the lecture's law (pairs and
walls) for the mesh and for a flat `Plane` under the same spheres, jitted, float64 and float32, after a
compiling call; rounds interleave every configuration, and the medians over rounds are reported. The
build is the host-side numpy work of `TriangleMesh` (topology, flat facets, the grid), once per mesh.

Writes benchmarks/results/mesh_cost.{md,json} (--quick: 1024 spheres, the two smaller floors, 2 rounds,
under $TMPDIR).
"""

import argparse
import datetime
import json
import os
import pathlib
import statistics
import sys
import tempfile
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxrot  # noqa: E402
from jaxrot import forces, walls  # noqa: E402
from jaxrot.walls import Plane, TriangleMesh  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from machine import cpu_model  # noqa: E402

PARAMS = jaxrot.ContactParams(k_n=1e5, gamma_n=5.0, gamma_t=5.0, mu=0.5)


def height(x, y):
    return 0.2 * np.sin(0.5 * x) * np.sin(0.5 * y)


def floor(side):
    """(vertices, faces) of the wavy floor over [0, side]^2, unit squares split in two."""
    g = np.arange(side + 1.0)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), height(gx, gy).ravel()], axis=1)
    i, j = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    a = (i * (side + 1) + j).ravel()
    b, c, d = a + side + 1, a + side + 2, a + 1
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def spheres(side, n, rng):
    xy = rng.uniform(1.0, side - 1.0, (n, 2))
    return np.concatenate([xy, height(xy[:, 0], xy[:, 1])[:, None] + 0.5 - 1e-3], axis=1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spheres", type=int, default=4096)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--cell", type=float, default=None, help="the grid's cell size (default: the mesh's, reach / 2)")
    args = ap.parse_args()
    sides = (32, 100, 224)
    n = args.spheres
    if args.quick:
        sides, n, args.rounds = (32, 100), 1024, 2
    rng = np.random.default_rng(0)
    rows, timers = [], {}
    for side in sides:
        v, f = floor(side)
        t0 = time.perf_counter()
        mesh = TriangleMesh(v, f, reach=0.5, cell=args.cell)
        grid = mesh._grid
        build = time.perf_counter() - t0
        memory = sum(a.nbytes for a in (*mesh._tables, grid["table"], grid["cell_row"]))
        x = spheres(side, n, rng)
        row = dict(triangles=len(f), side=side, build_s=build, columns=mesh.columns, cells=int(np.prod(grid["dims"])),
                   table_MB=memory / 1e6)
        rows.append(row)
        flat = np.concatenate([x[:, :2], np.full((n, 1), 0.5 - 1e-3)], axis=1)  # the same places on the plane
        for dtype in (np.float64, np.float32):
            for name, wall, at in (("mesh", mesh, x), ("plane", Plane((0, 0, 0), (0, 0, 1)), flat)):
                xs = jax.numpy.asarray(at, dtype)
                scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), walls=[wall], dt=1e-4)
                state = scene.init(at.astype(dtype), params=PARAMS)
                geometry = jax.jit(lambda y, scene=scene: walls.surfaces(scene.walls, y)[1])
                total = jax.jit(lambda y, scene=scene, state=state: forces.total_forces(
                    scene, y, state.v, state.omega, state.neighbors, state.history, PARAMS.astype(dtype))[0])
                for what, fn in (("surfaces", geometry), ("total_forces", total)):
                    fn(xs).block_until_ready()
                    timers[(side, np.dtype(dtype).name, name, what)] = (fn, xs)
    results = {k: [] for k in timers}
    keys = list(timers)
    for r in range(args.rounds):
        for k in keys[r % len(keys):] + keys[:r % len(keys)]:
            fn, xs = timers[k]
            reps = 20
            t0 = time.perf_counter()
            for _ in range(reps):
                out = fn(xs)
            out.block_until_ready()
            results[k].append((time.perf_counter() - t0) / reps)
    median = {k: statistics.median(v) for k, v in results.items()}
    for row in rows:
        for dtype in ("float64", "float32"):
            for what in ("surfaces", "total_forces"):
                row[f"{what}_{dtype}_mesh_ms"] = 1e3 * median[(row["side"], dtype, "mesh", what)]
                row[f"{what}_{dtype}_plane_ms"] = 1e3 * median[(row["side"], dtype, "plane", what)]

    out_dir = pathlib.Path(os.environ.get("TMPDIR", tempfile.gettempdir())) if args.quick else HERE / "results"
    meta = dict(date=datetime.date.today().isoformat(), cpu=cpu_model(), cores=os.cpu_count(), spheres=n,
                rounds=args.rounds, jax=jax.__version__, cell=args.cell)
    (out_dir / "mesh_cost.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    lines = [
        "# Triangle-mesh walls: build and contact cost",
        "",
        f"`python benchmarks/mesh_cost.py` on {meta['cpu']} ({meta['cores']} cores), {meta['date']}, jax "
        f"{meta['jax']}: {n} spheres of radius 0.5 on a wavy floor of triangles of legs 1 (the spheres' "
        f"diameter), medians of {args.rounds} interleaved rounds of 20 calls. `surfaces`: the contacts' "
        "geometry; `total_forces`: the lecture's law, pairs and walls. Plane: the same spheres on a flat "
        f"analytic plane. Grid cells of {'reach / 2 (the default)' if args.cell is None else args.cell}.",
        "",
        "| triangles | build (s) | columns | grid cells | tables (MB) | surfaces f64 mesh / plane (ms) | "
        "total_forces f64 mesh / plane (ms) | surfaces f32 mesh / plane (ms) | total_forces f32 mesh / plane "
        "(ms) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['triangles']} | {r['build_s']:.2f} | {r['columns']} | {r['cells']} | {r['table_MB']:.1f} | "
            f"{r['surfaces_float64_mesh_ms']:.2f} / {r['surfaces_float64_plane_ms']:.3f} | "
            f"{r['total_forces_float64_mesh_ms']:.2f} / {r['total_forces_float64_plane_ms']:.2f} | "
            f"{r['surfaces_float32_mesh_ms']:.2f} / {r['surfaces_float32_plane_ms']:.3f} | "
            f"{r['total_forces_float32_mesh_ms']:.2f} / {r['total_forces_float32_plane_ms']:.2f} |")
    (out_dir / "mesh_cost.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
