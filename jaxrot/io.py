"""Trajectories and checkpoints.

Trajectory frames go to files that OVITO and ParaView open, written by
maintained libraries: extended XYZ through `ase` and VTK unstructured-grid
point data (`.vtu`) through `meshio`. Each frame carries per-sphere arrays
radius, mass, velocity, omega (world frame) and orientation (unit quaternion,
scalar first: w, x, y, z). Extended XYZ stores numbers with 8 decimals (ase's
fixed format); `.vtu` stores them in binary, exactly. Next to the .vtu frames,
`trajectory.pvd` (a ParaView collection) lists them with their simulated
times, so ParaView plays the series against real time.

A checkpoint is the full `State` (x, v, q, omega, force, torque, history,
step, error flags and the neighbour list: indices, reference positions,
capacity and cell grid) plus a fingerprint of the scene, in one `numpy.savez`
file read back with `allow_pickle=False`. Continuing from a loaded checkpoint
gives results bit-identical to the uninterrupted run.

Every file is written atomically: to a temporary file in the same folder,
flushed to disk (fsync), then renamed over the target (`os.replace`), so a
run killed at any moment leaves either the old or the new file, never half of one.
"""

import contextlib
import dataclasses
import hashlib
import os
import pathlib
import tempfile
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

from jaxrot import neighbors as nlist
from jaxrot.laws.base import param_names

CHECKPOINT_VERSION = 2
POOL_FIELDS = ("active", "inserted", "removed", "removed_mass")
_UMASK = os.umask(0o022)
os.umask(_UMASK)


class CheckpointError(ValueError):
    """A checkpoint that cannot be read, or that belongs to another scene; the message names the file."""


# ---- atomic files ---------------------------------------------------------------

@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path next to `path`; on success fsync it and rename it over `path`.

    On an exception the temporary file is removed and `path` is left as it was.
    """
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp" + path.suffix)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes it private; give it the mode a plain open() would
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def _fsync_dir(folder):
    # the rename itself is durable only once the directory entry is on disk
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_text(path, text):
    """Write `text` to `path` atomically."""
    with atomic_path(path) as tmp:
        pathlib.Path(tmp).write_text(text)


# ---- frames ---------------------------------------------------------------------

def frame(scene, trajectory_or_state, i=None):
    """One frame as a dict of numpy arrays: step, x (N,3), v, omega, q (N,4), radius (N,), mass (N,).

    Pass a `State`, or a `Trajectory` and the frame index `i`. In a scene with
    inserters or outlets (`jaxrot.pool`) the frame holds the active spheres
    only, and "id" (M,) their indices in the scene.
    """
    t = trajectory_or_state
    pick = (lambda a: np.asarray(a)) if i is None else (lambda a: np.asarray(a[i]))
    active = t.active if hasattr(t, "active") else (None if t.pool is None else t.pool.active)
    keep = slice(None) if active is None else pick(active)
    f = {
        "step": int(pick(t.step)),
        "x": pick(t.x)[keep], "v": pick(t.v)[keep], "omega": pick(t.omega)[keep], "q": pick(t.q)[keep],
        "radius": np.asarray(scene.radius)[keep], "mass": np.asarray(scene.mass)[keep],
    }
    if active is not None:
        f["id"] = np.flatnonzero(keep)
    return f


def write_extxyz(path, scene, f):
    """Write frame `f` (see `frame`) to `path` in extended XYZ, through ase.

    Spheres are the dummy element X; arrays radius, mass, velocity, omega,
    orientation; the comment line holds step and time. A periodic box becomes
    the cell, with pbc on.
    """
    import ase
    import ase.io

    n = f["x"].shape[0]
    atoms = ase.Atoms(["X"] * n, positions=np.asarray(f["x"], float))
    if scene.box is not None:
        atoms.set_cell(np.asarray(scene.box, float))
        atoms.set_pbc(True)
    atoms.new_array("radius", np.asarray(f["radius"], float))
    atoms.new_array("mass", np.asarray(f["mass"], float))
    atoms.new_array("velocity", np.asarray(f["v"], float))
    atoms.new_array("omega", np.asarray(f["omega"], float))
    atoms.new_array("orientation", np.asarray(f["q"], float))
    if "id" in f:
        atoms.new_array("id", np.asarray(f["id"], int))
    atoms.info["step"] = int(f["step"])
    atoms.info["time"] = float(f["step"] * scene.dt)
    with atomic_path(path) as tmp:
        ase.io.write(tmp, atoms, format="extxyz")


def read_extxyz(path):
    """A frame dict (as `frame` gives) from an extended XYZ file written by `write_extxyz`."""
    import ase.io

    atoms = ase.io.read(path, format="extxyz")
    f = {
        "step": int(atoms.info["step"]),
        "x": atoms.get_positions(), "v": atoms.arrays["velocity"], "omega": atoms.arrays["omega"],
        "q": atoms.arrays["orientation"], "radius": atoms.arrays["radius"], "mass": atoms.arrays["mass"],
    }
    if "id" in atoms.arrays:
        f["id"] = atoms.arrays["id"]
    return f


def write_vtk(path, scene, f):
    """Write frame `f` to `path` as VTK unstructured-grid point data (.vtu), through meshio.

    Each sphere is a vertex cell; point data radius, mass, velocity,
    angular_velocity, orientation (binary, exact). ParaView draws them with the
    "Point Gaussian" representation scaled by radius.
    """
    import meshio

    n = f["x"].shape[0]
    mesh = meshio.Mesh(
        points=np.asarray(f["x"], float),
        cells=[("vertex", np.arange(n).reshape(-1, 1))],
        point_data={
            "radius": np.asarray(f["radius"], float),
            "mass": np.asarray(f["mass"], float),
            "velocity": np.asarray(f["v"], float),
            "angular_velocity": np.asarray(f["omega"], float),
            "orientation": np.asarray(f["q"], float),
            **({"id": np.asarray(f["id"], np.int64)} if "id" in f else {}),
        },
    )  # meshio's .vtu writer keeps no field data: the step is in the file name (`frame_path`)
    with atomic_path(path) as tmp:
        meshio.write(tmp, mesh, file_format="vtu")


def _step_of(path):
    name = pathlib.Path(path).name
    digits = name[len("frame_"):].split(".")[0]
    if not (name.startswith("frame_") and digits.isdigit()):
        raise ValueError(f"{path}: the step of a .vtu frame comes from its name frame_<step>.vtu (see frame_path).")
    return int(digits)


def read_vtk(path):
    """A frame dict from a .vtu file written by `write_vtk` and named by `frame_path`."""
    import meshio

    mesh = meshio.read(path, file_format="vtu")
    p = mesh.point_data
    f = {
        "step": _step_of(path),
        "x": mesh.points, "v": p["velocity"], "omega": p["angular_velocity"], "q": p["orientation"],
        "radius": p["radius"], "mass": p["mass"],
    }
    if "id" in p:
        f["id"] = p["id"]
    return f


FORMATS = {"extxyz": (".extxyz", write_extxyz, read_extxyz), "vtk": (".vtu", write_vtk, read_vtk)}


def frame_path(folder, step, fmt):
    """The file of the frame at `step` in `folder`: frame_000001200.extxyz, frame_000001200.vtu.

    Numbered files open as one time series in OVITO (frame_*.extxyz) and ParaView.
    """
    return pathlib.Path(folder) / f"frame_{int(step):09d}{FORMATS[fmt][0]}"


PVD_NAME = "trajectory.pvd"


def walls_path(folder, step):
    """The surface of moving walls at the frame of `step`: walls_000001200.vtu."""
    return pathlib.Path(folder) / f"walls_{int(step):09d}.vtu"


def write_frames(folder, scene, trajectory, formats=("extxyz", "vtk")):
    """Write every frame of a `Trajectory` to `folder`, one file per frame and format.

    With "vtk", the ParaView index folder/trajectory.pvd is then refreshed
    (`write_pvd`) to list every .vtu frame in the folder, including those
    written by earlier calls (a resumed run); moving walls get a surface per
    frame (walls_<step>.vtu, `write_walls`), listed beside the frames.
    """
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    moving = "vtk" in formats and any(w.motion is not None for w in scene.walls)
    for i in range(len(trajectory)):
        f = frame(scene, trajectory, i)
        for fmt in formats:
            FORMATS[fmt][1](frame_path(folder, f["step"], fmt), scene, f)
        if moving:  # the walls where they are at this frame (part 1 of the ParaView series)
            write_walls(walls_path(folder, f["step"]), scene, f["x"], step=f["step"])
    if "vtk" in formats:
        write_pvd(folder, scene.dt)


def write_pvd(folder, dt):
    """Write folder/trajectory.pvd atomically: a ParaView collection of the folder's .vtu frames.

    One DataSet per frame_<step>.vtu (and per walls_<step>.vtu of moving walls, part 1), in step order, with
    timestep = step * dt
    (the simulated time, in the scene's time unit), so ParaView opens the
    series with its real times (File > Open trajectory.pvd). Returns the path.
    """
    folder = pathlib.Path(folder)
    rows = "".join(
        f'    <DataSet timestep="{step * float(dt)!r}" group="" part="0" file="{frame_path(folder, step, "vtk").name}"/>\n'
        + (f'    <DataSet timestep="{step * float(dt)!r}" group="" part="1" file="{walls_path(folder, step).name}"/>\n'
           if walls_path(folder, step).exists() else "")
        for step in frame_steps(folder, "vtk")
    )
    text = (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
        f"  <Collection>\n{rows}  </Collection>\n"
        "</VTKFile>\n"
    )
    path = folder / PVD_NAME
    write_text(path, text)
    return path


def frame_steps(folder, fmt="extxyz"):
    """Sorted steps of the frames of format `fmt` in `folder`."""
    suffix = FORMATS[fmt][0]
    return sorted(int(p.name[6:-len(suffix)]) for p in pathlib.Path(folder).glob(f"frame_*{suffix}"))


def read_frames(folder, fmt="extxyz"):
    """All frames of format `fmt` in `folder`, in step order (a list of frame dicts)."""
    return [FORMATS[fmt][2](frame_path(folder, s, fmt)) for s in frame_steps(folder, fmt)]


# ---- checkpoints -------------------------------------------------------------------

def scene_fingerprint(scene, dtype) -> str:
    """sha256 of everything in `scene` that the arithmetic of a step depends on, and the dtype."""
    h = hashlib.sha256()

    def add(name, value):
        h.update(name.encode())
        h.update(np.ascontiguousarray(np.asarray(value, dtype=float)).tobytes() if not isinstance(value, str) else value.encode())

    add("dtype", str(np.dtype(dtype)))
    add("n", scene.n)
    for name in ("radius", "mass", "inertia"):
        add(name, getattr(scene, name))
    add("box", -1.0 if scene.box is None else scene.box)
    from jaxrot.walls import Plane

    if all(isinstance(w, Plane) and w.motion is None for w in scene.walls):  # (the fingerprint it had before)
        add("wall_points", np.array([w.point for w in scene.walls]).reshape(-1, 3))
        add("wall_normals", np.array([w.normal for w in scene.walls]).reshape(-1, 3))
    else:
        add("walls", "; ".join(w.describe() for w in scene.walls))
    add("gravity", np.zeros(3) if scene.gravity is None else scene.gravity)
    for name in ("dt", "skin", "cutoff", "max_overlap"):
        add(name, getattr(scene, name))
    for name in ("capacity", "capacity_multiplier"):
        add(name, repr(getattr(scene, name)))
    add("gravity_on", str(scene.gravity is not None))
    for name in ("orientation", "damping_velocity", "contact_arm"):
        add(name, str(getattr(scene, name)))
    add("law", repr(scene.law))
    if scene.species is not None:  # (a scene without species keeps the fingerprint it had before species)
        add("species", scene.species)
        add("wall_species", scene.wall_species)
    if scene.pooled:
        add("pool", "; ".join(item.describe() for item in scene.inserters + scene.outlets))
    if scene.lees_edwards is not None:
        add("lees_edwards", scene.lees_edwards.describe())
    return h.hexdigest()


def _params_array(params):
    """The law's parameters as one float array, in the order of their names (`jaxrot.laws.param_names`)."""
    return np.concatenate([np.ravel(np.asarray(getattr(params, k), float)) for k in param_names(params)])


def _cells_per_side(neighbors):
    """The cell grid of a neighbour list's cell list, (3,) ints, or (-1, -1, -1) without a cell list."""
    if neighbors.cell_list_fn is None:
        return np.full(3, -1)
    return np.array(neighbors.cell_list_fn.per_side)


def _wall_args(z, scene, dtype, path):
    """`State.walls` from a checkpoint: each moving wall's motion parameters, as saved."""
    from jaxrot.walls import initial_args

    out = []
    for k, args in enumerate(initial_args(scene.walls, dtype)):
        if args is not None:
            missing = [name for name in args if f"wall_{k}_{name}" not in z]
            if missing:
                raise CheckpointError(f"{path} has no motion parameters {missing} for walls[{k}]; it was written "
                                      "for a scene whose wall did not move.")
            args = {name: jnp.asarray(z[f"wall_{k}_{name}"], dtype) for name in args}
        out.append(args)
    return tuple(out)


def save_checkpoint(path, scene, state, params=None, **metadata):
    """Write `state` (and optionally `params` and scalar `metadata`) to `path` atomically.

    The file is a plain `numpy.savez` archive (no pickled objects). Extra
    `metadata` values must be numbers or strings; `load_checkpoint` returns them.
    """
    nb = state.neighbors
    leaves = jax.tree_util.tree_leaves(state.history)
    arrays = {
        "version": np.array(CHECKPOINT_VERSION),
        "fingerprint": np.array(scene_fingerprint(scene, state.x.dtype)),
        "n": np.array(scene.n),
        "dtype": np.array(str(state.x.dtype)),
        "dt": np.array(scene.dt),
        "n_walls": np.array(len(scene.walls)),
        "x": state.x, "v": state.v, "q": state.q, "omega": state.omega,
        "x_lo": np.zeros((0, 3)) if state.x_lo is None else state.x_lo,
        "force": state.force, "torque": state.torque,
        "step": state.step, "error": state.error,
        "n_history": np.array(len(leaves)),
        "neighbors_idx": nb.idx,
        "neighbors_reference_position": nb.reference_position,
        "neighbors_error": nb.error.code,
        "neighbors_capacity": np.array(nb.idx.shape[1]),
        "neighbors_max_occupancy": np.array(nb.max_occupancy),
        "neighbors_cell_list_capacity": np.array(-1 if nb.cell_list_capacity is None else nb.cell_list_capacity),
        "neighbors_cells_per_side": _cells_per_side(nb),
    }
    for k, leaf in enumerate(leaves):
        arrays[f"history_{k}"] = leaf
    if state.pool is not None:  # the pool (jaxrot.pool) and the spheres the list was built for
        arrays.update({f"pool_{name}": getattr(state.pool, name) for name in POOL_FIELDS})
        arrays["neighbors_active"] = nb.active
    if nb.built_at is not None:  # Lees-Edwards boundaries: the images' slide the offsets were taken at
        arrays["neighbors_built_at"] = nb.built_at
    for k, args in enumerate(state.walls):  # moving walls' motion parameters (State.walls)
        for name, value in (args or {}).items():
            arrays[f"wall_{k}_{name}"] = value
    if params is not None:
        arrays["params"] = _params_array(params)
        arrays["param_names"] = np.array(param_names(params))
    for key, value in metadata.items():
        arrays[f"meta_{key}"] = np.asarray(value)
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def _read_archive(path):
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint file.") from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        raise CheckpointError(
            f"{path} is not a readable jaxrot checkpoint (corrupt or truncated: {e}); "
            "delete it to start afresh, or restore an intact copy."
        ) from None


def _allocate_like(scene, x, cells):
    """A neighbour list of `scene` at x whose cell list has `cells` cells per axis.

    In free space the scene fits the cell grid to the positions a list is
    allocated at (`Scene._domain`: n = max(3, ceil(ptp / c + 2)) cells of size
    c = cutoff + skin, per axis); a rebuild orders the neighbours by cell, so
    to continue bit-identically the restored list must use the grid of the
    saved one. Positions clipped into a span of (n - 2.5) c, with two corners
    on its ends, give that grid whatever x is.
    """
    if scene.box is not None or np.any(cells < 0):
        return nlist.allocate(scene, x)
    c = scene.cutoff + scene.skin
    xs = np.asarray(x, float)
    lo = xs.min(axis=0)
    hi = lo + (cells - 2.5) * c
    probe = np.clip(xs, lo, hi)
    probe[0], probe[-1] = lo, hi
    return nlist.allocate(scene, jnp.asarray(probe, x.dtype))


def load_checkpoint(path, scene, params=None):
    """The `State` saved in `path`, ready to continue `scene` bit-identically.

    Returns (state, metadata) with the `save_checkpoint` metadata as a dict.
    Raises `CheckpointError` (naming the file) if it cannot be read, or was
    written for another scene, dtype or (when `params` is given) other contact
    parameters.
    """
    z = _read_archive(path)
    try:
        return _restore(path, scene, params, z)
    except KeyError as e:
        raise CheckpointError(f"{path} is not a complete jaxrot checkpoint (no entry {e}).") from None


def _restore(path, scene, params, z):
    if int(z["version"]) != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint version {int(z['version'])}; this jaxrot reads version {CHECKPOINT_VERSION} "
            "(version 2 added the low parts of float32 positions and warning flags): start the run afresh "
            "without --resume, or resume it with the jaxrot version that wrote it."
        )
    n, dtype = int(z["n"]), str(z["dtype"])
    if n != scene.n:
        raise CheckpointError(f"{path} holds {n} spheres but the scene has {scene.n}; it belongs to another scene.")
    if scene_fingerprint(scene, dtype) != str(z["fingerprint"]):
        what = []
        if float(z["dt"]) != scene.dt:
            what.append(f"dt {float(z['dt']):g} there, {scene.dt:g} here")
        if int(z["n_walls"]) != len(scene.walls):
            what.append(f"{int(z['n_walls'])} walls there, {len(scene.walls)} here")
        detail = "; ".join(what) or "radii, masses, box, walls, gravity, dt or physics switches differ"
        raise CheckpointError(
            f"{path} was written for a different scene ({detail}); resume with the scene file it was "
            "written for, or start afresh without --resume."
        )
    if params is not None and "params" in z and not np.array_equal(z["params"], _params_array(params)):
        names = tuple(z["param_names"].tolist()) if "param_names" in z else param_names(params)
        raise CheckpointError(
            f"{path} was written with contact parameters {names} = {z['params'].tolist()}, "
            f"the scene now gives {_params_array(params).tolist()}; resume with the parameters it was written with."
        )

    x = jnp.asarray(z["x"])
    capacity = int(z["neighbors_capacity"])
    cells = np.asarray(z["neighbors_cells_per_side"])
    nb = _allocate_like(scene, x, cells)
    cl_capacity = int(z["neighbors_cell_list_capacity"])
    # the capacities and the recorded indices and reference positions decide
    # the next rebuild and its outcome: restore them exactly
    idx, reference = jnp.asarray(z["neighbors_idx"]), jnp.asarray(z["neighbors_reference_position"])
    images = {}
    if scene.lees_edwards is not None:  # the offsets between the images as they had slid at the rebuild
        built_at = jnp.asarray(z["neighbors_built_at"], jnp.int32)
        slide = scene.lees_edwards.at(scene.box, scene.dt, built_at, x.dtype)
        offset, image = nlist.pair_offsets(reference, idx, scene.box, slide)
        images = dict(image=image, built_at=built_at)
    else:
        offset = nlist.pair_offsets(reference, idx, scene.box)
    nb = dataclasses.replace(
        nb,
        idx=idx,
        offset=offset,  # a function of the two (and the slide): recomputed, bit for bit
        **images,
        reference_position=reference,
        error=dataclasses.replace(nb.error, code=jnp.asarray(z["neighbors_error"])),
        max_occupancy=int(z["neighbors_max_occupancy"]),
        cell_list_capacity=None if cl_capacity < 0 else cl_capacity,
        active=jnp.asarray(z["neighbors_active"]) if scene.pooled else None,
    )
    if nb.idx.shape != (n, capacity) or not np.array_equal(_cells_per_side(nb), cells):
        raise CheckpointError(
            f"{path}: the neighbour list (capacity {capacity}, cells {cells.tolist()}) could not be rebuilt "
            f"for this scene (got {list(nb.idx.shape)}, {_cells_per_side(nb).tolist()})."
        )

    from jaxrot.initial import initial_history

    template = initial_history(scene, nb.idx.shape, x.dtype)
    leaves, treedef = jax.tree_util.tree_flatten(template)
    if int(z["n_history"]) != len(leaves):
        raise CheckpointError(f"{path} holds {int(z['n_history'])} history arrays; the scene's law needs {len(leaves)}.")
    history = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(z[f"history_{k}"]) for k in range(len(leaves))])

    from jaxrot.pool import Pool
    from jaxrot.state import State

    state = State(
        x=x, v=jnp.asarray(z["v"]), q=jnp.asarray(z["q"]), omega=jnp.asarray(z["omega"]),
        force=jnp.asarray(z["force"]), torque=jnp.asarray(z["torque"]),
        neighbors=nb, history=history,
        step=jnp.asarray(z["step"]), error=jnp.asarray(z["error"]),
        x_lo=jnp.asarray(z["x_lo"]) if z["x_lo"].shape[0] else None,
        walls=_wall_args(z, scene, x.dtype, path),
        pool=Pool(**{name: jnp.asarray(z[f"pool_{name}"]) for name in POOL_FIELDS}) if scene.pooled else None,
    )
    for name in ("x", "v", "q", "omega", "force", "torque"):
        a = getattr(state, name)
        if a.shape != (n, 4 if name == "q" else 3) or str(a.dtype) != dtype:
            raise CheckpointError(f"{path}: {name} has shape {a.shape} and dtype {a.dtype}; expected ({n}, 3) {dtype}.")
    metadata = {k[5:]: z[k].item() for k in z if k.startswith("meta_")}
    return state, metadata


# ---- pictures ----------------------------------------------------------------------

VIEWS = ("3d", "cut", "side", "top")


def _view_axes(view, x):
    """(screen right, screen up, towards the viewer) unit vectors for a view of positions x."""
    if view == "top":
        return np.eye(3)[0], np.eye(3)[1], np.eye(3)[2]
    if view in ("side", "cut"):
        return np.eye(3)[0], np.eye(3)[2], -np.eye(3)[1]
    # "3d": looking down at 25 degrees from a direction 35 degrees off the -y axis
    az, el = np.radians(35.0), np.radians(25.0)
    toward = np.array([-np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), np.sin(el)])
    right = np.cross([0.0, 0.0, 1.0], toward)
    right /= np.linalg.norm(right)
    return right, np.cross(toward, right), toward


def render_spheres(scene, f, color="speed", view="3d", ax=None, title=None, cmap="viridis"):
    """A picture of frame `f` (see `frame`): the spheres at their true size, drawn back to front.

    view "3d": an oblique view from above, spheres shaded darker with depth, so
    the inner layers read as inner; "cut": the section of the packing by the
    plane y = (mean y) through its middle, each sphere cut by it drawn as its
    disc in that plane (what a physical cut of a pile shows); "side" projects
    onto x-z (looking along +y) and "top" onto x-y, nearer spheres over farther.
    color "speed" colours by |v|, "spin" by |omega|. Walls are drawn as grey
    lines in "cut" and "side". Returns the matplotlib figure.
    """
    import matplotlib.pyplot as plt
    from matplotlib import colors as mcolors
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    if color not in ("speed", "spin"):
        raise ValueError(f"color = {color!r}; choose 'speed' or 'spin'.")
    if view not in VIEWS:
        raise ValueError(f"view = {view!r}; choose one of {VIEWS}.")
    x = np.asarray(f["x"], float)
    r = np.asarray(f["radius"], float)
    value = np.linalg.norm(np.asarray(f["v"] if color == "speed" else f["omega"], float), axis=1)
    right, up, toward = _view_axes(view, x)
    keep = np.ones(len(x), bool)
    if view == "cut":  # the spheres the mid-plane cuts, at the radius of their section
        dy = x[:, 1] - x[:, 1].mean()
        keep = np.abs(dy) < r
        r = np.sqrt(np.maximum(r**2 - dy**2, 0.0))
    if not keep.any():  # nothing crosses the mid-plane (a sparse gas): cut through the sphere nearest it
        nearest = int(np.argmin(np.abs(dy) - np.asarray(f["radius"], float)))
        keep[nearest], r[nearest] = True, float(np.asarray(f["radius"], float)[nearest])
    a, b, depth = x @ right, x @ up, x @ toward
    order = [i for i in np.argsort(depth) if keep[i]]  # farthest first
    if ax is None:
        span = (np.ptp(b) + 2 * r.max()) / max(np.ptp(a) + 2 * r.max(), 1e-12)
        fig, ax = plt.subplots(figsize=(7, float(np.clip(6 * span, 3, 8))), layout="constrained")
    else:
        fig = ax.figure
    norm = mcolors.Normalize(float(value.min()), float(value.max()) if value.max() > value.min() else value.min() + 1)
    rgba = plt.get_cmap(cmap)(norm(value))
    if view == "3d":  # depth cue: the farthest spheres at 45% brightness
        near = (depth - depth.min()) / max(np.ptp(depth), 1e-12)
        rgba[:, :3] *= (0.45 + 0.55 * near)[:, None]
    discs = PatchCollection([Circle((a[i], b[i]), r[i]) for i in order], facecolors=rgba[order], edgecolor="k",
                            linewidth=0.3)
    ax.add_collection(discs)
    pad = float(np.max(r))
    ax.set_xlim(a[keep].min() - pad, a[keep].max() + pad)
    ax.set_ylim(b[keep].min() - pad, b[keep].max() + pad)
    if view in ("cut", "side"):
        for wall in (w for w in scene.walls if w.kind == "plane"):  # a plane seen edge-on when its normal lies in the picture
            n2 = np.array([wall.normal @ right, wall.normal @ up])
            if abs(wall.normal @ toward) < 1e-9 and np.linalg.norm(n2) > 0:
                p2, t2 = np.array([wall.point @ right, wall.point @ up]), np.array([-n2[1], n2[0]])
                ends = p2 + np.outer([-1e6, 1e6], t2)
                ax.plot(ends[:, 0], ends[:, 1], color="0.4", linewidth=1.5)
    ax.set_aspect("equal")
    if view == "3d":
        ax.set_xticks([])
        ax.set_yticks([])
    else:
        ax.set_xlabel("xyz"[int(np.argmax(np.abs(right)))])
        ax.set_ylabel("xyz"[int(np.argmax(np.abs(up)))])
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=ax, label="speed |v|" if color == "speed" else "spin |omega|")
    if title:
        ax.set_title(title)
    return fig


def write_walls(path, scene, x, margin=None, step=0):
    """Write the scene's walls to `path` as a VTK surface (.vtu, through meshio), moving walls where they are at
    `step` with their motions' own parameters (a run whose `State.walls` were replaced moved otherwise).

    Each primitive draws its surface (`Wall.surface_mesh`): an infinite plane
    as the square on it, centred under the spheres, and a cylinder as the
    tube, covering the spheres' extent (positions x (N, 3)) plus `margin`
    (default two diameters); a spherical wall whole. Cell data "wall" is the
    index in `scene.walls`. ParaView shows it beside the frames (File > Open
    walls.vtu; `write_frames` writes walls_<step>.vtu per frame when walls move).
    """
    import meshio

    from jaxrot import walls as primitives

    x = np.asarray(x, float)
    margin = 4 * float(np.max(scene.radius)) if margin is None else float(margin)
    half = 0.5 * float(np.max(np.ptp(x, axis=0))) + margin
    centre = x.mean(axis=0)
    args = primitives.initial_args(scene.walls, np.float64)
    points, quads, index = [], [], []
    for k, wall in enumerate(scene.walls):
        if wall.motion is None:
            p, q = wall.surface_mesh(centre, half)
        else:
            d, rot, _, _ = (np.asarray(a) for a in wall.motion.frame(np.float64(step * scene.dt), args[k]))
            c = wall.motion.center
            p, q = wall.surface_mesh(c + rot.T @ (centre - c - d), half)
            p = c + d + (p - c) @ rot.T
        quads.append(q + sum(len(a) for a in points))
        points.append(p)
        index += [k] * len(q)
    mesh = meshio.Mesh(
        points=np.concatenate(points).reshape(-1, 3) if points else np.zeros((0, 3)),
        cells=[("quad", np.concatenate(quads).reshape(-1, 4) if quads else np.zeros((0, 4), int))],
        cell_data={"wall": [np.asarray(index, dtype=float)]},
    )
    with atomic_path(path) as tmp:
        meshio.write(tmp, mesh, file_format="vtu")
