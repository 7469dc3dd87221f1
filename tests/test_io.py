"""Trajectory files (extended XYZ via ase, VTK via meshio) and checkpoints (numpy, no pickle).

The central claim: loading a checkpoint and continuing gives a result
bit-identical to the uninterrupted run, including across neighbour-list rebuilds.
"""

import os
import pathlib
from xml.etree import ElementTree

import jax
import numpy as np
import pytest

import tomllib

import jaxrot
from jaxrot import cli, config, io
from jaxrot.cli import settling_scene

# 30 spheres falling into an open box, shared with test_cli.py (one Scene, so
# that both modules reuse its compiled code): after 0.2 s of fall the spheres
# have moved more than skin/2 and the neighbour list is rebuilt.
SCENE_TOML = """\
seed = 1
gravity = [0.0, 0.0, -9.81]

[spheres]
count = 30
radius = [0.4, 0.5]

[box]
lower = [0.0, 0.0, 0.0]
upper = [3.5, 3.5, 12.0]

[contact]
restitution = 0.5
contact_time = 0.01
gamma_t = 0.5
mu = 0.5

[time]
dt_fraction = 0.02
steps = {steps}

[output]
every = 200
checkpoint_every = 600
"""
SCENE, X0, V0, PARAMS = config.build(config.validate(tomllib.loads(SCENE_TOML.format(steps=6000))))
SEGMENT = 600


@pytest.fixture(scope="module")
def runs():
    """Three segments uninterrupted, with the state after the first kept."""
    s = SCENE.init(X0, V0, params=PARAMS)
    states = [s]
    for _ in range(3):
        s, traj = jaxrot.run(SCENE, s, PARAMS, SEGMENT, record_every=200, chunk_steps=SEGMENT)
        states.append(s)
    return states, traj


def test_frames_read_back_equal(runs, tmp_path):
    (_, _, _, final), traj = runs
    io.write_frames(tmp_path, SCENE, traj)
    assert io.frame_steps(tmp_path, "extxyz") == io.frame_steps(tmp_path, "vtk") == [1400, 1600, 1800]
    want = io.frame(SCENE, traj, 2)
    assert want["step"] == 1800 and np.array_equal(want["x"], np.asarray(final.x))
    vtk = io.read_frames(tmp_path, "vtk")[-1]
    xyz = io.read_frames(tmp_path, "extxyz")[-1]
    for key in ("x", "v", "omega", "q", "radius", "mass"):
        # VTK is binary float64: exact; extended XYZ prints 8 decimals (ase's format): within half of 1e-8
        assert np.array_equal(vtk[key], want[key]), key
        np.testing.assert_allclose(xyz[key], want[key], rtol=0, atol=5.1e-9, err_msg=key)
    assert vtk["step"] == xyz["step"] == 1800
    assert np.linalg.norm(want["v"], axis=1).max() > 1.0  # the frame moves: a swapped array would show


def read_pvd(path):
    """(file, time) of every DataSet of a ParaView collection, in file order, parsed with xml.etree."""
    root = ElementTree.parse(path).getroot()
    assert root.tag == "VTKFile" and root.get("type") == "Collection"
    return [(d.get("file"), float(d.get("timestep"))) for d in root.find("Collection").findall("DataSet")]


def one_frame(state):
    return jaxrot.Trajectory.concatenate([jax.tree_util.tree_map(lambda a: np.asarray(a)[None],
                                                                 jaxrot.Trajectory.of(state))])


def test_pvd_lists_every_vtu_frame_with_its_time(runs, tmp_path):
    states, traj = runs
    io.write_frames(tmp_path, SCENE, traj)
    pvd = tmp_path / "trajectory.pvd"
    assert read_pvd(pvd) == [(f"frame_{s:09d}.vtu", s * SCENE.dt) for s in (1400, 1600, 1800)]
    assert SCENE.dt * 1400 > 0.1  # real times, not frame numbers
    # a later call (an earlier frame here) refreshes the index: all frames of the folder, in step order
    io.write_frames(tmp_path, SCENE, one_frame(states[1]))
    entries = read_pvd(pvd)
    assert [f for f, _ in entries] == [io.frame_path(tmp_path, s, "vtk").name for s in io.frame_steps(tmp_path, "vtk")]
    assert [t for _, t in entries] == [s * SCENE.dt for s in (600, 1400, 1600, 1800)]
    assert all((tmp_path / f).is_file() for f, _ in entries)
    assert not list(tmp_path.glob(".*"))  # written through a renamed temporary file, none left over
    # without VTK frames there is nothing for ParaView to index
    io.write_frames(tmp_path / "xyz", SCENE, traj, formats=("extxyz",))
    assert not (tmp_path / "xyz" / "trajectory.pvd").exists()


def test_pvd_after_a_resumed_run_lists_the_frames_of_both_parts(tmp_path):
    out = tmp_path / "run"
    cli.run_to_folder(SCENE, X0, V0, PARAMS, 1200, out, 200, SEGMENT, picture=False, progress=False)
    pvd = out / "trajectory" / "trajectory.pvd"
    assert [f for f, _ in read_pvd(pvd)] == [f"frame_{s:09d}.vtu" for s in range(0, 1201, 200)]
    # continue the finished run for one more segment from its checkpoint
    cli.run_to_folder(SCENE, X0, V0, PARAMS, 1800, out, 200, SEGMENT, resume=True, picture=False, progress=False)
    steps = list(range(0, 1801, 200))
    assert read_pvd(pvd) == [(f"frame_{s:09d}.vtu", s * SCENE.dt) for s in steps]
    assert io.frame_steps(out / "trajectory", "vtk") == steps
    # a fresh run in the same folder starts a fresh index
    cli.run_to_folder(SCENE, X0, V0, PARAMS, 600, out, 200, SEGMENT, picture=False, progress=False)
    assert [t for _, t in read_pvd(pvd)] == [s * SCENE.dt for s in range(0, 601, 200)]


def test_continuing_from_a_checkpoint_is_bit_identical(runs, tmp_path):
    states, _ = runs
    path = tmp_path / "checkpoint.npz"
    io.save_checkpoint(path, SCENE, states[1], PARAMS, note="after one segment")
    state, meta = io.load_checkpoint(path, SCENE, PARAMS)
    assert meta == {"note": "after one segment"}
    assert state.neighbors.idx.shape == states[1].neighbors.idx.shape
    for _ in range(2):
        state = jaxrot.run(SCENE, state, PARAMS, SEGMENT, record_every=200, chunk_steps=SEGMENT)[0]
    want = states[3]
    # the continuation crossed a rebuild, so the restored list functions were exercised
    assert not np.array_equal(want.neighbors.reference_position, states[1].neighbors.reference_position)
    for name in ("x", "v", "q", "omega", "force", "torque", "step", "error"):
        assert np.array_equal(np.asarray(getattr(state, name)), np.asarray(getattr(want, name))), name
    assert np.array_equal(state.neighbors.idx, want.neighbors.idx)
    assert np.array_equal(state.neighbors.reference_position, want.neighbors.reference_position)


def test_checkpoint_has_no_pickles(runs, tmp_path):
    path = tmp_path / "c.npz"
    io.save_checkpoint(path, SCENE, runs[0][1], PARAMS)
    with np.load(path, allow_pickle=False) as z:
        assert {"x", "v", "q", "omega", "force", "torque", "step", "error", "neighbors_idx",
                "neighbors_reference_position", "neighbors_capacity", "fingerprint"} <= set(z.files)
        assert all(z[k].dtype != object for k in z.files)
        assert int(z["neighbors_capacity"]) == runs[0][1].neighbors.idx.shape[1]


def test_corrupt_truncated_and_foreign_checkpoints_name_the_file(runs, tmp_path):
    good = tmp_path / "good.npz"
    io.save_checkpoint(good, SCENE, runs[0][1], PARAMS)
    data = good.read_bytes()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(io.CheckpointError, match="truncated.npz is not a readable jaxrot checkpoint"):
        io.load_checkpoint(truncated, SCENE)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    with pytest.raises(io.CheckpointError, match="garbage.npz is not a readable"):
        io.load_checkpoint(garbage, SCENE)
    with pytest.raises(io.CheckpointError, match="missing.npz: no such checkpoint"):
        io.load_checkpoint(tmp_path / "missing.npz", SCENE)

    other_n = settling_scene(31)[0]
    with pytest.raises(io.CheckpointError, match=r"good.npz holds 30 spheres but the scene has 31"):
        io.load_checkpoint(good, other_n)
    other_dt = jaxrot.Scene(SCENE.radius, SCENE.mass, walls=SCENE.walls, gravity=SCENE.gravity, dt=SCENE.dt / 2)
    with pytest.raises(io.CheckpointError, match=r"good.npz was written for a different scene \(dt"):
        io.load_checkpoint(good, other_dt)
    no_friction = jaxrot.Scene(SCENE.radius, SCENE.mass, walls=SCENE.walls, gravity=SCENE.gravity, dt=SCENE.dt,
                               friction=False)
    with pytest.raises(io.CheckpointError, match="good.npz was written for a different scene"):
        io.load_checkpoint(good, no_friction)
    other_mu = jaxrot.ContactParams(PARAMS.k_n, PARAMS.gamma_n, PARAMS.gamma_t, 0.1)
    with pytest.raises(io.CheckpointError, match="good.npz was written with contact parameters"):
        io.load_checkpoint(good, SCENE, other_mu)


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path):
    path = tmp_path / "table.csv"
    io.write_text(path, "old\n")
    with pytest.raises(RuntimeError, match="disk full"):
        with io.atomic_path(path) as tmp:
            pathlib.Path(tmp).write_text("half of the new")
            raise RuntimeError("disk full")
    assert path.read_text() == "old\n"
    assert os.listdir(tmp_path) == ["table.csv"]  # no temporary file left behind


def test_render_refuses_an_unknown_colouring(runs):
    f = io.frame(SCENE, runs[0][1])
    with pytest.raises(ValueError, match="color = 'heat'; choose 'speed' or 'spin'"):
        io.render_spheres(SCENE, f, color="heat")


def test_extxyz_of_a_periodic_scene_carries_its_cell_and_pbc(tmp_path):
    import ase.io

    box = (3.0, 4.0, 5.0)
    scene = jaxrot.Scene([0.5, 0.5], [1.0, 1.0], box=box, dt=1e-3)
    state = scene.init([[0.5, 0.5, 0.5], [2.0, 3.0, 4.0]])
    io.write_frames(tmp_path, scene, one_frame(state), formats=("extxyz",))
    (path,) = sorted(tmp_path.glob("*.extxyz"))
    atoms = ase.io.read(path)
    assert atoms.pbc.tolist() == [True, True, True]
    np.testing.assert_array_equal(atoms.cell.lengths(), box)
    free = io.frame(SCENE, one_frame(SCENE.init(X0, V0, params=PARAMS)), 0)  # the closed box: no cell
    io.write_extxyz(tmp_path / "free.extxyz", SCENE, free)
    assert ase.io.read(tmp_path / "free.extxyz").pbc.tolist() == [False, False, False]


def test_walls_are_written_as_one_quad_per_plane_on_the_plane(tmp_path):
    import meshio

    io.write_walls(tmp_path / "walls.vtu", SCENE, X0)
    mesh = meshio.read(tmp_path / "walls.vtu")
    quads = mesh.cells_dict["quad"]
    assert len(quads) == len(SCENE.walls) == 5  # the open box: floor and four sides
    for k, wall in enumerate(SCENE.walls):
        corners = mesh.points[quads[k]]
        np.testing.assert_allclose((corners - wall.point) @ wall.normal, 0.0, atol=1e-12)  # on its plane
        # it covers every sphere's projection onto the plane
        on_plane = X0 - ((X0 - wall.point) @ wall.normal)[:, None] * wall.normal
        lo, hi = corners.min(0), corners.max(0)
        assert np.all(on_plane >= lo - 1e-9) and np.all(on_plane <= hi + 1e-9), k
    np.testing.assert_array_equal(mesh.cell_data["wall"][0], np.arange(5))
