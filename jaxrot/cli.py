"""Command line.

    jaxrot run [SCENE.toml] [--out DIR] [--resume] [--steps S] ...
        Run a scene file, or the default scene (2,000 spheres settling into an
        open box) when none is given. Writes to DIR (default jaxrot-out/):
        trajectory/frame_*.extxyz and frame_*.vtu (with trajectory.pvd, the
        ParaView index with the frames' times), energy.csv, checkpoint.npz
        and final.png. A killed run continues where its last checkpoint left
        off with --resume, bit-identically and without losing frames.
    jaxrot bench [--per-side N] [--seconds T] [--float32]
        A few seconds of a dense periodic fcc packing (4 N^3 spheres, 12 contacts
        each); prints particle-steps per second.
    jaxrot calibrate CONFIG.toml [--out DIR]
        Fit contact parameters of a scene to an observed trajectory (the .vtu
        frames of a run); writes to DIR (default jaxrot-calibration/)
        calibration.csv (loss and values per iteration), calibration.json
        (fitted values, standard errors, sliding fraction) and calibration.png.

A mistake in a scene or config file is reported as one paragraph on stderr
(the file, the key, what is allowed) with exit code 2.
"""

import argparse
import csv
import dataclasses
import importlib.util
import io as _stdio
import json
import math
import pathlib
import shutil
import sys
import time

import numpy as np

ENERGY_COLUMNS = ("step", "time", "kinetic", "rotational", "gravitational", "elastic", "total")
EXIT_USER_ERROR = 2
EXIT_NOT_AVAILABLE = 3


class UserError(Exception):
    """A mistake the user can fix: printed without a traceback, exit code 2."""


def settling_scene(n_spheres=2000, seed=0):
    """Polydisperse spheres on a loose lattice above the floor of an open box, under gravity.

    Returns (scene, x, params). Radii 0.4..0.5, density 1, a box of side about
    sqrt(n)/2 diameters, restitution 0.5 and a contact duration of 10 ms for the
    lightest pair; dt is a fiftieth of it, so 8000 steps cover the 1.6 s of the fall.
    """
    import jaxrot

    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.4, 0.5, n_spheres)
    mass = 4 / 3 * math.pi * radius**3
    per_side = max(2, int(math.ceil(math.sqrt(n_spheres / 8))))
    layers = int(math.ceil(n_spheres / per_side**2))
    spacing = 1.1
    i = np.arange(n_spheres)
    lattice = np.stack([i % per_side, (i // per_side) % per_side, i // per_side**2], axis=1)
    x = (lattice + 0.5) * spacing + rng.uniform(-0.04, 0.04, (n_spheres, 3))
    x[:, 2] += 0.1
    side = per_side * spacing
    walls = [w for w in jaxrot.box_walls((0, 0, 0), (side, side, layers * spacing * 2)) if w.normal[2] >= 0]
    lightest = np.sort(mass)[:2]
    params = jaxrot.params_from_restitution(0.5, 1e-2, lightest[0], lightest[1], gamma_t=0.5, mu=0.5)
    t_c = jaxrot.contact_duration(params, lightest[0], lightest[1])
    scene = jaxrot.Scene(radius, mass, walls=walls, gravity=(0, 0, -9.81), dt=float(t_c) / 50)
    return scene, x, params


def dense_scene(cells_per_side=5, seed=0):
    """The benchmark scene: a dense periodic fcc packing, every sphere touching its 12 neighbours.

    4 n^3 unit spheres (diameter 1, mass 1) on an fcc lattice of nearest-neighbour
    spacing 0.99 (each contact overlaps by 0.01), random velocities of speed
    0.1 and spins of 0.2, restitution 0.8, gamma_t = 0.5, mu = 0.5, dt = t_c/50,
    no gravity. Returns (scene, x, v, params).
    """
    import jaxrot

    rng = np.random.default_rng(seed)
    a = 0.99 * math.sqrt(2.0)  # the cube of the fcc cell; its face diagonal is the contact spacing
    basis = np.array([[0, 0, 0], [0, 0.5, 0.5], [0.5, 0, 0.5], [0.5, 0.5, 0]])
    cells = np.stack(np.meshgrid(*[np.arange(cells_per_side)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    x = (a * (cells + basis + 0.25)).reshape(-1, 3)
    n = len(x)
    d = rng.normal(size=(n, 3))
    v = 0.1 * d / np.linalg.norm(d, axis=1, keepdims=True)
    params = jaxrot.params_from_restitution(0.8, 1e-2, 1.0, 1.0, gamma_t=0.5, mu=0.5)
    t_c = float(jaxrot.contact_duration(params, 1.0, 1.0))
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=[cells_per_side * a] * 3, dt=t_c / 50)
    return scene, x, v, params


# ---- the run driver -------------------------------------------------------------

_ENERGY_FNS = {}


def _energy_fn(scene, state):
    """Jitted energy of a frame (x, v, omega) with the neighbour list rebuilt at x (same capacity)."""
    import jax
    import jax.numpy as jnp

    import jaxrot
    from jaxrot.neighbors import rebuild_now

    key = (id(scene), state.neighbors.idx.shape)
    if key not in _ENERGY_FNS:

        def fn(s, x, v, omega, params, active, step):
            nb = rebuild_now(scene, s.neighbors, x, active, step)
            lo = None if s.x_lo is None else jnp.zeros_like(x)  # a frame holds x rounded to its dtype
            pool = None if s.pool is None else dataclasses.replace(s.pool, active=active)
            e = jaxrot.energy(scene, s.replace(x=x, v=v, omega=omega, neighbors=nb, x_lo=lo, pool=pool, step=step),
                              params)
            return e, nb.did_buffer_overflow

        _ENERGY_FNS.clear()  # one scene at a time: keep the cache small
        _ENERGY_FNS[key] = (scene, jax.jit(fn))
    return _ENERGY_FNS[key][1]


def frame_energies(scene, state, trajectory, params):
    """Energy rows (dicts with ENERGY_COLUMNS) of every frame of `trajectory`.

    `state` supplies a neighbour list of the right capacity; a frame whose
    neighbours do not fit gets a freshly allocated list.
    """
    import jax.numpy as jnp

    import jaxrot
    from jaxrot import neighbors as nlist

    fn = _energy_fn(scene, state)
    rows = []
    for i in range(len(trajectory)):
        x, v, omega = trajectory.x[i], trajectory.v[i], trajectory.omega[i]
        active = None if trajectory.active is None else trajectory.active[i]
        step = int(trajectory.step[i])
        e, overflow = fn(state, x, v, omega, params, active, jnp.asarray(step, jnp.int32))
        if bool(overflow):
            pool = None if state.pool is None else dataclasses.replace(state.pool, active=active)
            s = state.replace(x=x, v=v, omega=omega, neighbors=nlist.allocate(scene, x, active=active, step=step),
                              x_lo=None if state.x_lo is None else np.zeros_like(x), pool=pool,
                              step=jnp.asarray(step, jnp.int32))
            e = jaxrot.energy(scene, s, params)
        rows.append({"step": step, "time": step * scene.dt, **{k: float(e[k]) for k in ENERGY_COLUMNS[2:]}})
    return rows


def _write_energy(path, rows):
    from jaxrot import io

    buf = _stdio.StringIO()
    w = csv.DictWriter(buf, fieldnames=ENERGY_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (r[k] if k == "step" else repr(float(r[k]))) for k in ENERGY_COLUMNS})
    io.write_text(path, buf.getvalue())


def read_energy(path):
    """The energy table written by `jaxrot run`: a dict column -> numpy array."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) if k != "step" else np.array([int(r[k]) for r in rows])
            for k in ENERGY_COLUMNS}


def _clear_outputs(out):
    """Remove the files a previous run left in `out` (only those `jaxrot run` writes)."""
    from jaxrot import io

    for name in ("checkpoint.npz", "energy.csv", "final.png"):
        (out / name).unlink(missing_ok=True)
    traj = out / "trajectory"
    if traj.is_dir():
        for p in list(traj.glob("frame_*.extxyz")) + list(traj.glob("frame_*.vtu")) + list(traj.glob("walls_*.vtu")):
            p.unlink()
        (traj / io.PVD_NAME).unlink(missing_ok=True)
        (traj / "walls.vtu").unlink(missing_ok=True)


def run_to_folder(scene, x, v, params, n_steps, out, every, checkpoint_every, formats=("extxyz", "vtk"),
                  resume=False, picture=True, progress=True, log=print, active=None):
    """Run `scene` for `n_steps`, writing frames, energies, checkpoints and a picture to `out`.

    The run advances in segments of `checkpoint_every` steps counted from step
    0 (each one `jaxrot.run` call recording every `every` steps); after each
    segment its frames, the energy table and then the checkpoint are written,
    each atomically. With `resume`, the state comes from out/checkpoint.npz and
    the segments continue on the same schedule, so the result is bit-identical
    to an uninterrupted run and the frames written after the checkpoint by a
    killed run are rewritten identically.

    Returns a dict: state (final), before/after (energy dicts), compile_s,
    timed_s, timed_steps.
    """
    import jax

    import jaxrot
    from jaxrot import io

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    traj_dir = out / "trajectory"
    traj_dir.mkdir(exist_ok=True)
    ckpt = out / "checkpoint.npz"
    energy_csv = out / "energy.csv"

    for stale in list(out.glob(".*.tmp*")) + list(traj_dir.glob(".*.tmp*")):
        stale.unlink()  # half-written files of a killed run (never renamed into place)
    if resume:
        if not ckpt.exists():
            raise UserError(f"--resume: {ckpt} does not exist; there is no run to resume in {out} (run without --resume).")
        state, meta = io.load_checkpoint(ckpt, scene, params)
        if int(meta.get("every", every)) != every or int(meta.get("checkpoint_every", checkpoint_every)) != checkpoint_every:
            raise UserError(
                f"--resume: {ckpt} was written with output every {meta.get('every')} and checkpoint_every "
                f"{meta.get('checkpoint_every')} steps, the scene now asks for {every} and {checkpoint_every}; "
                "resume with the settings it was written with."
            )
        rows = [r for r in _read_rows(energy_csv) if r["step"] <= int(state.step)]
        log(f"resuming from {ckpt} at step {int(state.step)}")
    else:
        _clear_outputs(out)
        state = scene.init(x, v, params=params, active=active)
        if scene.walls:
            io.write_walls(traj_dir / "walls.vtu", scene, np.asarray(state.x))
        first = jaxrot.Trajectory.concatenate([jax.tree_util.tree_map(lambda a: np.asarray(a)[None], jaxrot.Trajectory.of(state))])
        io.write_frames(traj_dir, scene, first, formats)
        rows = frame_energies(scene, state, first, params)
        _write_energy(energy_csv, rows)
        io.save_checkpoint(ckpt, scene, state, params, every=every, checkpoint_every=checkpoint_every)
    before = {k: rows[0][k] for k in ENERGY_COLUMNS[2:]}

    bar = None
    start = int(state.step)
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_steps * scene.n, initial=start * scene.n, unit=" particle-steps", unit_scale=True,
                   desc=f"{scene.n} spheres", dynamic_ncols=True, file=sys.stderr)
    compile_s, timed_s, timed_steps = 0.0, 0.0, 0
    try:
        while int(state.step) < n_steps:
            segment = min(checkpoint_every - int(state.step) % checkpoint_every, n_steps - int(state.step))
            t0 = time.perf_counter()
            try:
                state, traj = jaxrot.run(scene, state, params, segment, record_every=every, chunk_steps=segment)
            except jaxrot.SimulationError as e:
                if e.trajectory is not None and len(e.trajectory):
                    io.write_frames(traj_dir, scene, e.trajectory, formats)
                raise
            jax.block_until_ready(state.x)
            elapsed = time.perf_counter() - t0
            if compile_s == 0.0:
                compile_s = elapsed  # the first segment compiles
            else:
                timed_s += elapsed
                timed_steps += segment
            # frames and energies first, then the checkpoint: a kill in between
            # only leaves frames that a resumed run rewrites identically
            io.write_frames(traj_dir, scene, traj, formats)
            rows += frame_energies(scene, state, traj, params)
            _write_energy(energy_csv, rows)
            io.save_checkpoint(ckpt, scene, state, params, every=every, checkpoint_every=checkpoint_every)
            if bar is not None:
                bar.set_postfix_str(f"step {int(state.step)}/{n_steps}", refresh=False)
                bar.update(segment * scene.n)
    finally:
        if bar is not None:
            bar.close()
    after = {k: rows[-1][k] for k in ENERGY_COLUMNS[2:]}
    if picture:
        import matplotlib

        matplotlib.use("Agg")  # files only, no display needed
        import matplotlib.pyplot as plt

        fig, (left, right) = plt.subplots(1, 2, figsize=(12, 5.5), layout="constrained")
        f = io.frame(scene, state)
        when = f"step {int(state.step)}, t = {int(state.step) * scene.dt:.4g}"
        io.render_spheres(scene, f, color="speed", view="3d", ax=left, title=f"{when}: the spheres")
        io.render_spheres(scene, f, color="speed", view="cut", ax=right, title="cut through the middle (plane y = mean y)")
        with io.atomic_path(out / "final.png") as tmp:
            fig.savefig(tmp, dpi=120, format="png")
        plt.close(fig)
    return {"state": state, "before": before, "after": after, "compile_s": compile_s,
            "timed_s": timed_s, "timed_steps": timed_steps}


def _read_rows(path):
    if not pathlib.Path(path).exists():
        return []
    t = read_energy(path)
    return [{k: t[k][i] for k in ENERGY_COLUMNS} for i in range(len(t["step"]))]


def _report(scene, params, result, n_steps, out, picture=True, formats=("extxyz", "vtk"), log=print):
    import jaxrot

    final = result["state"]
    log(f"{scene}")
    log(f"{scene.n} spheres, {n_steps} steps of dt = {scene.dt:.3g} (t = {n_steps * scene.dt:.3g})")
    log(f"first segment (with compilation): {result['compile_s']:.2f} s")
    if result["timed_steps"]:
        rate = scene.n * result["timed_steps"] / result["timed_s"]
        slots = " (every slot of the pool, waiting spheres too)" if scene.pooled else ""
        log(f"particle-steps per second{slots}: {rate:,.0f} ({result['timed_s']:.2f} s for {result['timed_steps']} "
            "steps)")
    else:
        log("particle-steps per second: n/a (the run fit in its first, compiling segment)")
    log(f"contacts per sphere at the end: {float(jaxrot.contacts_per_sphere(scene, final)):.2f}")
    before, after = result["before"], result["after"]
    log("energy budget          start            end")
    for key in before:
        log(f"  {key:<13} {before[key]:>14.6g} {after[key]:>14.6g}")
    if scene.pooled:  # spheres came and went: the difference is not what the contacts dissipated
        pool = final.pool
        log(f"  {'start - end':<13} {'':>14} {before['total'] - after['total']:>14.6g} (an open scene: "
            f"{int(np.sum(pool.inserted))} spheres in, {int(np.sum(pool.removed))} out, "
            f"{float(np.sum(pool.removed_mass)):.6g} mass out)")
    else:
        log(f"  {'dissipated':<13} {'':>14} {before['total'] - after['total']:>14.6g}")
    frames = " and ".join({"extxyz": "frame_*.extxyz", "vtk": "frame_*.vtu with trajectory.pvd"}[f] for f in formats)
    if scene.walls:
        frames += ", walls.vtu"
    log(f"wrote {out}/: trajectory/ ({frames}), energy.csv, checkpoint.npz" + (", final.png" if picture else ""))


def _cmd_run(args):
    import jax

    from jaxrot import config as cfg

    if args.scene is None:
        if not args.float32:
            jax.config.update("jax_enable_x64", True)
        scene, x, params = settling_scene(args.spheres if args.spheres is not None else 2000)
        x = x.astype(np.float32 if args.float32 else np.float64)
        v, active = None, None
        n_steps = args.steps if args.steps is not None else 8000
        every = args.every if args.every is not None else 500
        chunk = args.checkpoint_every if args.checkpoint_every is not None else 500
        formats, picture = ("extxyz", "vtk"), True
    else:
        if args.spheres is not None or args.float32:
            raise UserError("--spheres and --float32 apply to the default scene only; set [spheres] count and dtype "
                            f"in {args.scene}.")
        path = pathlib.Path(args.scene)
        c = cfg.load(path)
        if c.dtype == "float64":
            jax.config.update("jax_enable_x64", True)
        scene, x, v, params = cfg.build(c, path.parent, path)
        active = cfg.start_active(c, scene.n)
        n_steps = args.steps if args.steps is not None else c.time.steps
        every = args.every if args.every is not None else c.output.every
        chunk = args.checkpoint_every if args.checkpoint_every is not None else c.output.checkpoint_every
        formats, picture = tuple(c.output.formats), c.output.picture
    if n_steps < 1 or every < 1 or chunk < 1:
        raise UserError(f"--steps ({n_steps}), --every ({every}) and --checkpoint-every ({chunk}) must be > 0.")
    if n_steps % every or chunk % every:
        raise UserError(f"--steps ({n_steps}) and --checkpoint-every ({chunk}) must be multiples of --every ({every}).")
    out = pathlib.Path(args.out)
    result = run_to_folder(scene, x, v, params, n_steps, out, every, chunk, formats,
                           resume=args.resume, picture=picture, progress=not args.quiet, active=active)
    if args.scene is not None and pathlib.Path(args.scene).resolve() != (out / "scene.toml").resolve():
        shutil.copyfile(args.scene, out / "scene.toml")  # what was run, next to what it produced
    _report(scene, params, result, n_steps, out, picture, formats)
    return 0


def _cmd_bench(args):
    import jax

    import jaxrot

    jax.config.update("jax_enable_x64", not args.float32)
    scene, x, v, params = dense_scene(args.per_side)
    omega = 0.2 * np.random.default_rng(1).normal(size=x.shape) / np.sqrt(3)
    dtype = np.float32 if args.float32 else np.float64
    state = scene.init(x.astype(dtype), v.astype(dtype), omega.astype(dtype), params=params)
    contacts = float(jaxrot.contacts_per_sphere(scene, state))
    state = jaxrot.run(scene, state, params, args.chunk, chunk_steps=args.chunk)  # compiles
    jax.block_until_ready(state.x)
    rates = []
    t_end = time.perf_counter() + args.seconds
    while time.perf_counter() < t_end or len(rates) < 3:
        t0 = time.perf_counter()
        state = jaxrot.run(scene, state, params, args.chunk, chunk_steps=args.chunk)
        jax.block_until_ready(state.x)
        rates.append(scene.n * args.chunk / (time.perf_counter() - t0))
    rates = np.array(rates)
    print(f"{scene}")
    print(f"dense periodic fcc packing: {scene.n} spheres, {contacts:.2f} contacts per sphere at the start, "
          f"{np.dtype(dtype).name}, {jax.devices()[0].platform}")
    print(f"particle-steps per second: {np.median(rates):,.0f} (median of {rates.size} chunks of {args.chunk} steps; "
          f"min {rates.min():,.0f}, max {rates.max():,.0f})")
    return 0


CALIBRATE_API = ("trajectory_residuals", "mean_squared", "fit")


def _calibrate_module():
    """jaxrot.calibrate if it is there with the functions this command uses, else None."""
    if importlib.util.find_spec("jaxrot.calibrate") is None:
        return None
    from jaxrot import calibrate

    return calibrate if all(hasattr(calibrate, f) for f in CALIBRATE_API) else None


def _cmd_calibrate(args):
    import jax

    from jaxrot import config as cfg
    from jaxrot import io

    path = pathlib.Path(args.config)
    job = cfg.load_calibration(path)  # the calibration file and its scene file, validated before anything runs
    scene_path = (path.parent / job.scene)
    scene_config = cfg.load(scene_path)
    observed_dir = path.parent / job.observed
    if not observed_dir.is_dir() or not io.frame_steps(observed_dir, "vtk"):
        raise UserError(f"{path}: 'observed' = {job.observed!r}: {observed_dir} holds no frame_*.vtu frames; "
                        "give the trajectory folder of a run (jaxrot run writes DIR/trajectory).")
    calibrate = _calibrate_module()
    if calibrate is None:
        print(f"jaxrot calibrate: {path} is valid, but calibration is not available yet in this version "
              f"(jaxrot.calibrate with {', '.join(CALIBRATE_API)} is missing).", file=sys.stderr)
        return EXIT_NOT_AVAILABLE
    if scene_config.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    scene, _, _, params = cfg.build(scene_config, scene_path.parent, scene_path)

    if scene.pooled:
        raise UserError(f"{path}: the scene {scene_path} has inserters or outlets: its frames hold the spheres active "
                        "at each frame, which a trajectory fit cannot compare; calibrate against a scene without them "
                        "(or fit from Python with jaxrot.calibrate.observable_residuals).")
    frames = io.read_frames(observed_dir, "vtk")
    steps = np.array([f["step"] for f in frames])
    gaps = np.diff(steps)
    if steps.size < 2 or np.any(gaps != gaps[0]):
        raise UserError(f"{path}: 'observed' = {job.observed!r}: the frames in {observed_dir} must be at least two, "
                        f"evenly spaced (they are at steps {steps.tolist()[:6]}{'...' if steps.size > 6 else ''}); "
                        "give the trajectory folder of one run.")
    if frames[0]["x"].shape[0] != scene.n or not np.allclose(frames[0]["radius"], scene.radius, rtol=1e-12, atol=0):
        raise UserError(f"{path}: 'observed' = {job.observed!r}: the frames hold {frames[0]['x'].shape[0]} spheres "
                        f"that are not the {scene.n} spheres (radii) of the scene {scene_path}; give the scene file "
                        "the observed run was made with.")
    dtype = np.dtype(scene_config.dtype)
    f0 = frames[0]
    state0 = scene.init(f0["x"].astype(dtype), f0["v"].astype(dtype), f0["omega"].astype(dtype), f0["q"].astype(dtype),
                        params=params)
    field_of = {"x": "x", "v": "v", "omega": "omega", "q": "q"}
    observed = {k: np.stack([f[field_of[k]] for f in frames[1:]]).astype(dtype) for k in job.fields}
    n_steps, every = int(steps[-1] - steps[0]), int(gaps[0])
    residuals = calibrate.trajectory_residuals(scene, state0, observed, n_steps, every, fields=tuple(job.fields))
    names = list(job.guess)
    print(f"fitting {', '.join(names)} to {len(frames) - 1} frames of {observed_dir} ({', '.join(job.fields)}; "
          f"{scene.n} spheres, {n_steps} steps)", flush=True)
    try:
        result = calibrate.fit(calibrate.mean_squared(residuals), base=params, guess=dict(job.guess),
                               max_iter=job.max_iter)
    except calibrate.CalibrationError as e:
        print(f"jaxrot calibrate: {path}: the fit failed: {e}", file=sys.stderr)
        return 1
    except ValueError as e:  # a guess outside its range, or a field the observations do not constrain
        raise UserError(f"{path}: {e}") from None
    # compiled once for the Jacobian and the fitted run below (called directly, each would run op by op)
    residuals = jax.jit(residuals)
    try:
        uncertainty = calibrate.gauss_newton_uncertainty(residuals, result)
    except ValueError as e:
        uncertainty = {"std": {k: float("nan") for k in names}, "sigma": float("nan"), "note": str(e)}
    # which contacts slide in the fitted simulation (mu is identifiable only from sliding contact-steps)
    fitted_run = residuals(result.full_params)[1]["trajectory"]
    slip = calibrate.slip_statistics(scene, fitted_run, result.full_params)

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    buf = _stdio.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["iteration", "loss", *names])
    for h in result.history:
        w.writerow([h["iteration"], repr(float(h["loss"])), *[repr(float(h["params"][k])) for k in names]])
    io.write_text(out / "calibration.csv", buf.getvalue())
    summary = {
        "config": str(path), "scene": str(scene_path), "observed": str(observed_dir), "frames": len(frames) - 1,
        "fields": list(job.fields), "reason": result.reason, "converged": bool(result.converged),
        "iterations": int(result.n_iter), "loss": float(result.loss),
        "guess": {k: float(job.guess[k]) for k in names},
        "fitted": {k: float(result.params[k]) for k in names},
        "std": {k: float(uncertainty["std"][k]) for k in names}, "residual_sigma": float(uncertainty["sigma"]),
        "scene_file": {k: float(getattr(params, k)) for k in names},
        "sliding_fraction": float(slip["sliding_fraction"]), "contact_steps": int(slip["contact_steps"]),
    }
    io.write_text(out / "calibration.json", json.dumps(summary, indent=1) + "\n")
    _plot_fit(out / "calibration.png", result, names)

    print(f"{result.reason} after {result.n_iter} iterations, loss {result.loss:.6g}"
          + ("" if result.converged else " (not converged)"))
    print("parameter       guess          fitted    std error    scene file")
    for k in names:
        print(f"  {k:<10} {job.guess[k]:>10.6g} {result.params[k]:>15.9g} {summary['std'][k]:>12.3g} "
              f"{summary['scene_file'][k]:>13.6g}")
    print(f"std error: Gauss-Newton, sigma^2 (J^T J)^-1 with the residual scale sigma = {summary['residual_sigma']:.3g} "
          "estimated from the fit")
    print(f"sliding contact-steps in the fitted run: {slip['sliding']} of {slip['contact_steps']} "
          f"({slip['sliding_fraction']:.2f}); mu is identifiable only from sliding ones")
    print(f"wrote {out}/: calibration.csv (loss and parameters per iteration), calibration.json (the result), "
          "calibration.png (the loss curve)")
    return 0


def _plot_fit(path, result, names):
    """The loss and the fitted values (relative to the final ones) against iteration, to path (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxrot import io

    it = [h["iteration"] for h in result.history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5), layout="constrained")
    a.semilogy(it, [max(h["loss"], 1e-300) for h in result.history], "o-", ms=3)
    a.set_xlabel("iteration")
    a.set_ylabel("loss (mean squared residual)")
    for k in names:
        b.plot(it, [h["params"][k] / result.params[k] for h in result.history], "o-", ms=3, label=k)
    b.set_xlabel("iteration")
    b.set_ylabel("value / fitted value")
    b.legend()
    fig.suptitle(f"jaxrot calibrate: {result.reason} after {result.n_iter} iterations")
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def _parser():
    parser = argparse.ArgumentParser(prog="jaxrot", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scene file, or the default scene (spheres settling into a box)")
    run.add_argument("scene", nargs="?", help="a TOML scene file (see jaxrot.config); default: the embedded scene")
    run.add_argument("--out", default="jaxrot-out", help="output folder (default jaxrot-out)")
    run.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    run.add_argument("--steps", type=int, help="number of steps (default: the scene's; 8000 for the default scene)")
    run.add_argument("--every", type=int, help="steps between trajectory frames (default: the scene's; 500)")
    run.add_argument("--checkpoint-every", "--chunk", dest="checkpoint_every", type=int,
                     help="steps between checkpoints, one compiled segment (default: the scene's; 500)")
    run.add_argument("--spheres", type=int, help="number of spheres of the default scene (default 2000)")
    run.add_argument("--float32", action="store_true", help="run the default scene in float32 (default float64)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    bench = sub.add_parser("bench", help="a few seconds of a dense periodic fcc packing: particle-steps per second")
    bench.add_argument("--per-side", type=int, default=5,
                       help="fcc cells per side; 4 N^3 spheres (default 5: 500)")
    bench.add_argument("--seconds", type=float, default=3.0, help="timed seconds after compilation (default 3)")
    bench.add_argument("--chunk", type=int, default=200, help="steps per timed chunk (default 200)")
    bench.add_argument("--float32", action="store_true", help="float32 (default float64)")
    cal = sub.add_parser("calibrate", help="fit contact parameters of a scene to an observed trajectory")
    cal.add_argument("config", help="a TOML calibration file (see jaxrot.config.CalibrationConfig)")
    cal.add_argument("--out", default="jaxrot-calibration", help="output folder (default jaxrot-calibration)")
    return parser


def main(argv=None):
    parser = _parser()
    args = parser.parse_args(argv)
    from jaxrot.config import ConfigError
    from jaxrot.errors import SimulationError
    from jaxrot.io import CheckpointError

    try:
        if args.command == "run":
            return _cmd_run(args)
        if args.command == "bench":
            if args.per_side < 2 or args.seconds <= 0 or args.chunk < 1:
                parser.error("--per-side must be >= 2, --seconds > 0 and --chunk >= 1")
            return _cmd_bench(args)
        return _cmd_calibrate(args)
    except (UserError, ConfigError, CheckpointError) as e:
        print(f"jaxrot {args.command}: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except SimulationError as e:
        print(f"jaxrot {args.command}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"jaxrot {args.command}: interrupted; continue with --resume.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
