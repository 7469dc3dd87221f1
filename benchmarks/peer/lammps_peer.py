"""LAMMPS peer for the jaxrot benchmarks: the same scene run with ``pair_style gran/hooke``.

``run_lammps(...)`` takes plain numpy arrays, runs LAMMPS in a child Python
process and returns a plain dict of timings and observables.  numpy + lammps
only; jaxrot is never imported.

Install (PyPI wheel, GRANULAR and OPENMP included)::

    pip install lammps mpich

Why a child process
    * ``liblammps.so`` from the wheel needs ``libmpi.so.12``, which the ``mpich``
      wheel puts in ``<venv>/lib`` -- not on the loader path, so a bare
      ``import lammps`` fails with ``OSError: libmpi.so.12``.  Either start Python
      with ``LD_LIBRARY_PATH=<venv>/lib`` (it must be set before the process
      starts), or preload that file with ``ctypes.CDLL(..., RTLD_GLOBAL)`` before
      the import; ``_import_lammps`` does the latter, so no env var is needed.
      (libmpi.so.12 finds its own libfabric/ucx through its RUNPATH.)
    * ``OMP_NUM_THREADS`` and ``OMP_WAIT_POLICY`` are read once, when LAMMPS's
      bundled libgomp loads; a fresh process per run makes them reliable and keeps
      LAMMPS threads out of the caller's (e.g. JAX's) process.
    The interpreter is ``python=`` or ``$LAMMPS_PEER_PYTHON`` or ``sys.executable``.

Contact model, read from the docs and the source of LAMMPS 22Jul2025
    (docs: https://docs.lammps.org/pair_gran.html, doc/src/pair_gran.rst;
    source: src/GRANULAR/pair_gran_hooke.cpp, PairGranHooke::compute)

    F = (Kn*delta*n - m_eff*gamma_n*v_n) - (Kt*Delta_s_t + m_eff*gamma_t*v_t)

    * ``Kn`` is a plain linear spring, force/distance: the code uses
      ``ccel = kn*(radsum-r)/r``, i.e. Kn*delta with delta = R_i + R_j - r, no
      radius or diameter factor (that factor exists only in gran/hertz/history).
    * ``gamma_n``, ``gamma_t`` are in 1/time and are multiplied by
      m_eff = M_i M_j / (M_i + M_j).  jaxrot's gamma is force per unit velocity,
      hence gamman_lammps = gamma_n / m_eff, gammat_lammps = gamma_t / m_eff.
      That is exact only when every pair has the same m_eff, i.e. one mass; for
      polydisperse mass with damping we raise ValueError.
    * ``Kt`` = 0 and style ``gran/hooke`` (not ``/history``): no tangential
      spring, history-free viscous friction.  ``dampflag`` = 1 keeps the
      tangential damping (dampflag 0 sets gamma_t to 0).  ``xmu`` = mu.
    * Tangential velocity: the source uses the full relative surface velocity,
      v_t,rel = v_t + n x (R_i w_i + R_j w_j), n = (x_i - x_j)/r, with the full
      radii (not the contact-point distance).  F_t = -v_t,rel/|v_t,rel| *
      min(m_eff*gammat*|v_t,rel|, xmu*|F_n|), torque_i = -R_i n x F_t.  Same as
      jaxrot's convention.  Note the cap uses |F_n| (absolute value).
    * Normal attraction: NOT clamped by default.  Current LAMMPS zeroes an
      attractive normal force (damping exceeding the spring when separating) only
      with the ``limit_damping`` keyword; versions before ~2021 always clamped.
      ``run_lammps(limit_damping=...)`` selects it; default False = LAMMPS default.
    * Integration: ``fix nve/sphere`` velocity Verlet, I = 2/5 m R^2.  Forces are
      evaluated with the half-step velocities, as in any velocity-dependent
      velocity Verlet.
"""

import ctypes
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def run_lammps(x, v, omega, radius, mass, box, k_n, gamma_n, gamma_t, mu, dt, skin, n_steps,
               threads=1, gravity=None, walls=(), dimension=3, seed=0, warmup_steps=0,
               limit_damping=False, python=None, pair_style=None, pair_coeff=None, sort=True, floor=None,
               types=None, box_lo=None, boundary=None, variables=(), snapshots=()):
    """Run the scene in LAMMPS gran/hooke and return timings and observables.

    Parameters follow jaxrot's conventions (see module docstring): ``gamma_n``,
    ``gamma_t`` in force per relative velocity; ``box`` = 3 edge lengths of a
    periodic box with its corner at the origin.  ``threads`` > 1 uses the
    OPENMP package (``-sf omp -pk omp threads``); 1 uses the plain styles.
    ``seed`` is accepted for API symmetry; the LAMMPS run is deterministic and
    uses no random numbers.
    ``limit_damping=True`` adds LAMMPS's keyword that zeroes attractive normal
    forces (match it to jaxrot's choice; the default False is LAMMPS's default).
    ``python``: interpreter with lammps installed for the child process.
    ``pair_style``: a LAMMPS pair_style line to run instead of gran/hooke with
    the converted coefficients (e.g. ``"gran/hooke/history 2e5 NULL 50 NULL 0.5 1"``,
    LAMMPS' own meaning of every number); ``k_n``, ``gamma_n``, ``gamma_t``,
    ``mu`` and ``limit_damping`` are then ignored.
    ``pair_coeff``: the text of a ``pair_style granular`` pair_coeff after the
    type numbers (e.g. ``"hertz/material 1e6 0.5 0.3 tangential mindlin NULL 1.0 0.5"``),
    run as ``pair_style granular`` / ``pair_coeff * * <text>``; the same is then ignored.
    ``floor``: the height of a floor plane (z up) with the pair's law, LAMMPS'
    ``fix wall/gran`` (zplane; the box is then not periodic in z, and every
    sphere must stay inside it); needs ``pair_style`` or ``pair_coeff``.
    ``walls``: walls with the pair's law (needs ``pair_coeff``, one text),
    each a text: the geometry part of a ``fix wall/gran granular <coeff> ...``
    command (e.g. ``"zcylinder 3.0"``, ``"zplane 0 NULL wiggle z 0.2 0.5"``,
    ``"zplane 0 NULL shear x 1.0"``), or ``"region <region args>"``: a region
    (e.g. ``"region cylinder z 0 0 3 0 8 side in open 1 open 2 rotate v_theta 0 0 0 0 0 1"``)
    whose surface is the wall (``fix wall/gran/region``).
    ``box_lo``: (3,) the box's lower corner (default the origin; a zcylinder's
    axis is x = y = 0); ``boundary``: LAMMPS' boundary line (default periodic,
    ``p p f`` with a floor); ``variables``: LAMMPS ``variable`` lines (e.g.
    ``"theta equal 0.5*step*dt"``) for the walls' motion.
    ``snapshots``: step counts (increasing, each in (0, ``n_steps``]) after which the positions
    are also kept: the run is split there into consecutive ``run k pre no post no`` segments
    (the same trajectory as one run, bit for bit: checked on a bed settling in a lifted region,
    whose motion variable is written with ``step*dt``; with LAMMPS' ``time``, which each run
    restarts from its own atime, the segments part from one run at roundoff).
    ``sort``: False switches off LAMMPS' spatial sorting of atoms.
    ``types``: (N,) 0-based species of the spheres (LAMMPS atom types 1..S);
    ``pair_coeff`` is then a dict ``{(i, j): text}`` (0-based, i <= j) and
    LAMMPS mixes the pairs not given.

    Returns a dict: ``wall_s`` (the timed ``n_steps`` only, after setup and
    ``warmup_steps``), ``cpu_s`` (process CPU time of the same span, all
    threads), ``particle_steps_per_s``, ``contacts_per_sphere``
    (overlapping pairs per sphere, each pair counted for both), ``kinetic_energy``
    (sum 1/2 m v^2), ``rotational_energy`` (sum 1/5 m R^2 w^2), final ``x``
    (wrapped into the box), ``image`` (periodic image flags), ``v``, ``omega``
    sorted by atom id (= input order), ``force`` and ``torque`` from the last force
    evaluation (with ``n_steps = warmup_steps = 0``: the contact forces at the
    input state), ``lammps_version``, ``threads``, and
    ``lammps_params`` (the converted pair_style numbers); with ``snapshots``,
    ``snapshots``: {step: (N, 3) positions sorted by atom id} (``wall_s``/``cpu_s`` then span
    every segment, the copies included).
    """
    if walls and pair_coeff is None:
        raise ValueError("walls= needs the law as pair_coeff= (fix wall/gran granular takes its text)")
    if floor is not None and pair_style is None and pair_coeff is None:
        raise ValueError("floor= needs the law as pair_style= or pair_coeff= (fix wall/gran takes its text)")
    x, v, omega = (np.array(a, dtype=float).reshape(-1, 3) for a in (x, v, omega))
    n = len(x)
    radius = np.broadcast_to(np.asarray(radius, dtype=float), (n,)).copy()
    mass = np.broadcast_to(np.asarray(mass, dtype=float), (n,)).copy()
    box = np.asarray(box, dtype=float).reshape(3)
    if dimension not in (2, 3):
        raise ValueError("dimension must be 2 or 3")
    if dimension == 2 and np.any(x[:, 2] != 0.0):
        raise ValueError("dimension=2 needs z = 0 for every sphere")
    if not 0.0 <= mu <= 1e4:
        raise ValueError("LAMMPS accepts xmu in [0, 1e4]")
    snapshots = [int(k) for k in snapshots]
    if snapshots and not (all(a < b for a, b in zip([0] + snapshots, snapshots)) and snapshots[-1] <= n_steps):
        raise ValueError(f"snapshots = {snapshots} must increase within (0, n_steps = {n_steps}]")

    # Exact damping conversion needs a single m_eff, i.e. one particle mass.
    if pair_coeff is not None:
        pair_style = "granular"
    if pair_style is not None:
        k_n = gamma_n = gamma_t = mu = 0.0
    if (gamma_n != 0 or gamma_t != 0) and np.ptp(mass) > 1e-12 * mass.max():
        raise ValueError("gran/hooke scales gamma by the pair's m_eff; jaxrot's per-velocity "
                         "damping converts exactly only for monodisperse mass "
                         "(or gamma_n == gamma_t == 0)")
    m_eff = 0.5 * float(mass[0])
    params = dict(
        kn=float(k_n), kt=0.0, gamman=float(gamma_n / m_eff), gammat=float(gamma_t / m_eff),
        xmu=float(mu), dampflag=1,
    )
    job = dict(
        x=x, v=v, omega=omega, radius=radius, mass=mass, box=box,
        gravity=np.zeros(3) if gravity is None else np.asarray(gravity, dtype=float).reshape(3),
        dt=float(dt), skin=float(skin), n_steps=int(n_steps), warmup_steps=int(warmup_steps),
        threads=int(threads), dimension=int(dimension), limit_damping=bool(limit_damping),
        pair_style="" if pair_style is None else str(pair_style),
        pair_coeff="" if pair_coeff is None else repr(pair_coeff), sort=bool(sort),
        types=np.zeros(n, np.int64) if types is None else np.asarray(types, np.int64),
        floor=np.nan if floor is None else float(floor), **params,
        walls=np.array(list(walls), dtype=str), variables=np.array(list(variables), dtype=str),
        box_lo=np.zeros(3) if box_lo is None else np.asarray(box_lo, dtype=float).reshape(3),
        boundary=boundary or "", snapshots=np.array(snapshots, dtype=np.int64),
    )

    python = python or os.environ.get("LAMMPS_PEER_PYTHON") or sys.executable
    env = dict(os.environ, OMP_NUM_THREADS=str(int(threads)), OMP_WAIT_POLICY="PASSIVE")
    with tempfile.TemporaryDirectory(prefix="lammps_peer_") as tmp:
        np.savez(os.path.join(tmp, "job.npz"), **job)
        proc = subprocess.run([python, os.path.abspath(__file__), tmp], env=env,
                              capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"LAMMPS child failed (rc {proc.returncode}):\n"
                               f"{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
        with np.load(os.path.join(tmp, "result.npz")) as f:
            out = {k: f[k] for k in f.files}
    for k in ("wall_s", "cpu_s", "particle_steps_per_s", "contacts_per_sphere",
              "kinetic_energy", "rotational_energy"):
        out[k] = float(out[k])
    out["lammps_version"] = int(out["lammps_version"])
    out["threads"] = int(threads)
    out["lammps_params"] = params
    if snapshots:
        out["snapshots"] = {k: out.pop(f"snapshot_{k}") for k in snapshots}
    return out


def add_results_arguments(ap, results):
    """--out (the results folder, default `results`) and --render, for a comparison script that writes
    <stem>.json and renders <stem>.md from it."""
    ap.add_argument("--out", default=results)
    ap.add_argument("--render", action="store_true", help="rewrite the .md from the committed .json, run nothing")


def render_committed(args, stem, render):
    """With --render: render(the committed <stem>.json, out) and True; else False."""
    if not args.render:
        return False
    with open(os.path.join(args.out, stem + ".json")) as f:
        render(json.load(f), args.out)
    return True


def git_commit(root):
    """The short hash of HEAD in the repository at `root`, with "+uncommitted" if tracked files changed; "?"
    without git."""
    try:
        head = subprocess.run(["git", "-C", root, "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", root, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        return head + ("+uncommitted" if dirty else "")
    except OSError:
        return "?"


def write_results(out, stem, data, render):
    """<stem>.json from data, then render(data, out) (its .md)."""
    with open(os.path.join(out, stem + ".json"), "w") as f:
        json.dump(data, f, indent=1)
    render(data, out)


def _import_lammps():
    """Import lammps, preloading the mpich wheel's libmpi.so.12 so liblammps.so can load.

    ``import lammps`` itself succeeds; liblammps.so is dlopen-ed only when a
    ``lammps.lammps()`` is created, and that is where a missing libmpi.so.12
    fails.  Once a library with that SONAME is loaded RTLD_GLOBAL, the loader
    reuses it, which is equivalent to LD_LIBRARY_PATH=<venv>/lib.
    """
    lib = os.path.join(sys.prefix, "lib", "libmpi.so.12")
    if os.path.exists(lib):
        ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)
    import lammps
    return lammps


def _num(value):
    """Full-precision plain float text for LAMMPS (numpy 2 repr would add 'np.float64(...)')."""
    return repr(float(value))


def _pair_coeffs(text):
    """The pair_coeff commands of run_lammps' pair_coeff (the repr of a text or a {(i, j): text} dict)."""
    if not text:
        return ["pair_coeff * *"]
    import ast

    value = ast.literal_eval(text)
    if isinstance(value, str):
        return [f"pair_coeff * * {value}"]
    return [f"pair_coeff {i + 1} {j + 1} {t}" for (i, j), t in sorted(value.items())]


def _run_here(job):
    """Build and run the scene in this process (the child); returns the result dict."""
    lammps = _import_lammps()
    n = len(job["x"])
    threads = int(job["threads"])
    args = ["-log", "none", "-screen", "none", "-nocite"]
    if threads > 1:
        args += ["-sf", "omp", "-pk", "omp", str(threads)]
    lmp = lammps.lammps(cmdargs=args)
    box = job["box"]
    dim = int(job["dimension"])
    # 2d LAMMPS wants a z slab around z = 0; 3d uses the box corner at box_lo (the origin by default).
    lo = job["box_lo"]
    zlo, zhi = (-0.5, 0.5) if dim == 2 else (lo[2], lo[2] + box[2])
    boundary = str(job["boundary"]) or "p p " + ("p" if np.isnan(job["floor"]) else "f")
    lmp.commands_list([
        "units lj",
        f"dimension {dim}",
        "atom_style sphere",
        "atom_modify map array" + ("" if job.get("sort", True) else " sort 0 0.0"),
        f"boundary {boundary}",
        "comm_modify vel yes",  # gran pair styles need ghost velocities
        f"region box block {_num(lo[0])} {_num(lo[0] + box[0])} {_num(lo[1])} {_num(lo[1] + box[1])} "
        f"{_num(zlo)} {_num(zhi)}",
        f"create_box {int(job['types'].max()) + 1} box",
    ])
    # Wrap into [lo, lo + L) ourselves so LAMMPS never drops an atom on a face.
    x = np.mod(job["x"] - lo, box)
    x[x >= box] -= box[np.nonzero(x >= box)[1]]
    x = x + lo
    if dim == 2:
        x[:, 2] = 0.0
    created = lmp.create_atoms(n, list(range(1, n + 1)), (job["types"] + 1).tolist(), x.ravel().tolist(),
                               job["v"].ravel().tolist())
    if created != n or lmp.get_natoms() != n:
        raise RuntimeError(f"created {created} of {n} atoms")
    # Per-atom radius, mass, omega written straight into LAMMPS's arrays
    # (single MPI rank, so local atoms = all atoms; index by id).
    order = lmp.numpy.extract_atom("id")[:n] - 1
    lmp.numpy.extract_atom("radius")[:n] = job["radius"][order]
    lmp.numpy.extract_atom("rmass")[:n] = job["mass"][order]
    lmp.numpy.extract_atom("omega")[:n] = job["omega"][order]

    limit = " limit_damping" if job["limit_damping"] else ""
    style = str(job["pair_style"]) or (
        f"gran/hooke {_num(job['kn'])} {_num(job['kt'])} {_num(job['gamman'])} "
        f"{_num(job['gammat'])} {_num(job['xmu'])} {int(job['dampflag'])}{limit}"
    )
    lmp.commands_list([
        f"pair_style {style}",
        *_pair_coeffs(str(job["pair_coeff"])),
        f"neighbor {_num(job['skin'])} bin",
        "neigh_modify delay 0 every 1 check yes",
        f"timestep {_num(job['dt'])}",
        "fix integrate all nve/sphere",
        "compute contacts all contact/atom",
        "thermo 0",
        "thermo_style custom step",
    ])
    g = job["gravity"]
    if np.any(g != 0):
        gmag = float(np.linalg.norm(g))
        gdir = g / gmag
        lmp.command(f"fix gravity all gravity {_num(gmag)} vector {_num(gdir[0])} {_num(gdir[1])} {_num(gdir[2])}")
    if not np.isnan(job["floor"]):  # the pair's law on a floor plane
        if str(job["pair_coeff"]):
            import ast

            coeff = ast.literal_eval(str(job["pair_coeff"]))
            if not isinstance(coeff, str):
                raise ValueError("floor= takes one pair_coeff text (no types)")
            wall = f"granular {coeff}"
        else:
            # a classic style's coefficients, then limit_damping, then the wall (fix wall/gran's order)
            wall = " ".join([str(job["pair_style"]).split()[0].removeprefix("gran/")]
                            + str(job["pair_style"]).split()[1:])
        lmp.command(f"fix floor all wall/gran {wall} zplane {_num(job['floor'])} NULL")
    for line in job["variables"]:
        lmp.command(f"variable {line}")
    for k, text in enumerate(job["walls"]):  # walls with the pair's law
        import ast

        coeff = ast.literal_eval(str(job["pair_coeff"]))
        if not isinstance(coeff, str):
            raise ValueError("walls= take one pair_coeff text (no types)")
        text = str(text)
        if text.startswith("region "):
            lmp.command(f"region wall{k} {text.removeprefix('region ')}")
            lmp.command(f"fix wall{k} all wall/gran/region granular {coeff} region wall{k}")
        else:
            lmp.command(f"fix wall{k} all wall/gran granular {coeff} {text}")
    if dim == 2:
        lmp.command("fix twod all enforce2d")

    # Setup (neighbor build etc.) and warm-up stay outside the timed region;
    # "pre no" then skips a redundant re-setup for the timed run.
    lmp.command(f"run {int(job['warmup_steps'])} post no")
    get = lambda name: np.array(lmp.numpy.extract_atom(name)[:n])[np.argsort(lmp.numpy.extract_atom("id")[:n])]
    kept, done = {}, 0
    c0, t0 = time.process_time(), time.perf_counter()
    for k in [int(s) for s in job.get("snapshots", ())]:  # consecutive segments, the positions after each
        lmp.command(f"run {k - done} pre no post no")
        kept[f"snapshot_{k}"], done = get("x"), k
    if int(job["n_steps"]) > done or not kept:
        lmp.command(f"run {int(job['n_steps']) - done} pre no post no")
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0

    ids = lmp.numpy.extract_atom("id")[:n]
    order = np.argsort(ids)
    xf, vf, wf, rad, m = get("x"), get("v"), get("omega"), get("radius"), get("rmass")
    force, torque = get("f"), get("torque")
    # Image flags are packed IMGBITS per dimension with offset IMGMAX (build dependent).
    img = np.array(lmp.numpy.extract_atom("image")[:n], dtype=np.int64)[order]
    bits, mask, imax = (lmp.extract_setting(k) for k in ("IMGBITS", "IMGMASK", "IMGMAX"))
    image = np.stack([((img >> (d * bits)) & mask) - imax for d in range(3)], axis=1)
    contacts = np.array(lmp.numpy.extract_compute("contacts", lammps.LMP_STYLE_ATOM,
                                                  lammps.LMP_TYPE_VECTOR)[:n])
    version = lmp.version()
    lmp.close()
    return dict(
        wall_s=wall,
        cpu_s=cpu,  # all threads; cpu_s / wall_s shows how many cores the run really got
        particle_steps_per_s=n * int(job["n_steps"]) / wall if wall > 0 else np.inf,
        contacts_per_sphere=contacts.sum() / n,
        kinetic_energy=0.5 * np.sum(m * np.sum(vf**2, axis=1)),
        rotational_energy=0.5 * np.sum(0.4 * m * rad**2 * np.sum(wf**2, axis=1)),
        x=xf, v=vf, omega=wf, image=image, force=force, torque=torque, lammps_version=version, **kept,
    )


if __name__ == "__main__":  # child process: job.npz in, result.npz out
    with np.load(os.path.join(sys.argv[1], "job.npz")) as f:
        _job = {k: f[k] for k in f.files}
    np.savez(os.path.join(sys.argv[1], "result.npz"), **_run_here(_job))
