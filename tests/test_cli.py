"""The command line: scene-file validation, `jaxrot run` outputs, kill and resume, bench, calibrate."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time
import tomllib

import numpy as np
import pytest

from jaxrot import cli, config, io
from test_io import PARAMS, SCENE, SCENE_TOML, V0, X0, read_pvd

def write_scene(folder, steps=3000, text=None):
    path = pathlib.Path(folder) / "scene.toml"
    path.write_text(text if text is not None else SCENE_TOML.format(steps=steps))
    return path


def run_cli(capsys, *argv):
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


# ---- validation: each kind of mistake --------------------------------------------

MISTAKES = [
    # (edit of the valid file, text the message must contain)
    (("count = 30", "count = 30\ncolour = 'red'"),
     r"unknown key 'spheres.colour' in \[spheres\]; allowed keys: count, radius, density, file"),
    (("seed = 1", "seed = 1\ntimestep = 0.1"), r"unknown key 'timestep' in the top level; allowed keys: seed"),
    (("steps = 3000", "steps = '3000'"), r"'time.steps' = '3000' \(str\): Input should be a valid integer"),
    (("steps = 3000", "steps = 3000.5"), r"'time.steps' = 3000.5 \(float\): Input should be a valid integer"),
    (("steps = 3000", ""), r"missing key 'time.steps' \(allowed: number of steps, a whole number > 0\)"),
    (("steps = 3000", "steps = -10"), r"'time.steps' = -10 \(int\): Input should be greater than 0"),
    (("restitution = 0.5", "restitution = 1.5"),
     r"'contact.restitution' = 1.5 \(float\): Input should be less than or equal to 1 "
     r"\(allowed: coefficient of restitution in \(0, 1\]\)"),
    (("dt_fraction = 0.02", "dt_fraction = 0.5"), r"'time.dt_fraction' = 0.5 .*less than or equal to 0.1"),
    (("radius = [0.4, 0.5]", "radius = [0.5, 0.4]"), r"'spheres.radius': radius = \[0.5, 0.4\] must be > 0"),
    (("radius = [0.4, 0.5]", "radius = 'big'"), r"'spheres.radius' = 'big' \(str\) is not allowed; allowed: a radius"),
    (("gravity = [0.0, 0.0, -9.81]", "gravity = [0.0, -9.81]"), r"'gravity' = \[0.0, -9.81\] \(list\): List should"),
    (("upper = [3.5, 3.5, 12.0]", "upper = [3.5, 3.5, -1.0]"), r"'box': upper = \[3.5, 3.5, -1.0\] must exceed lower"),
    (("mu = 0.5", "mu = 0.5\nk_n = 1e4"), r"'contact': give either restitution and contact_time, or k_n"),
    (("[output]", "[physics]\norientation = 'euler'\n[output]"),
     r"'physics.orientation' = 'euler' \(str\): Input should be 'exponential', 'lecture' or 'none'"),
    (("[output]", "[physics]\ndamping_velocity = 'full'\n[output]"),
     r"'physics.damping_velocity' = 'full' \(str\): Input should be 'predicted' or 'half_step'"),
    (("[output]", "[physics]\npair_kernel = 'gpu'\n[output]"),
     r"'physics.pair_kernel' = 'gpu' \(str\): Input should be 'auto', 'jax' or 'cpu'"),
    (("checkpoint_every = 600", "checkpoint_every = 300"), r"checkpoint_every = 300 must be a multiple of every = 200"),
    (("count = 30", "count = 3000"), r"'spheres.count' = 3000: at most \d+ spheres .* fit in the box"),
    (("seed = 1", "seed = = 1"), r"is not valid TOML"),
]


@pytest.mark.parametrize("edit, message", MISTAKES, ids=[m[1][:40] for m in MISTAKES])
def test_each_mistake_is_reported_with_file_and_key(tmp_path, capsys, edit, message):
    old, new = edit
    text = SCENE_TOML.format(steps=3000)
    assert old in text
    path = write_scene(tmp_path, text=text.replace(old, new))
    rc, out, err = run_cli(capsys, "run", str(path), "--out", str(tmp_path / "out"))
    assert rc == 2
    assert err.startswith(f"jaxrot run: {path}")
    assert "Traceback" not in err and err.count("\n") == 1  # one paragraph
    import re

    assert re.search(message, err), err
    assert not (tmp_path / "out").exists()  # nothing ran


WALLS_TOML = SCENE_TOML.format(steps=3000).replace(
    "restitution = 0.5\ncontact_time = 0.01\ngamma_t = 0.5\nmu = 0.5\n",
    'lammps = "hooke 1e5 20 tangential linear_history 5e4 0.5 0.5 rolling sds 1e4 0 0"\n'
    'walls = "hooke 1e5 20 tangential linear_history 5e4 0.5 1.0 rolling sds 1e4 0 1.0"\n')


def test_walls_of_their_own_material(tmp_path, capsys):
    """[contact] walls = "<LAMMPS text>": the walls are species 1 with those coefficients against the spheres."""
    scene, x, v, params = config.build(config.validate(tomllib.loads(WALLS_TOML)))
    assert scene.n_species == 2 and np.all(scene.species == 0) and all(w.species == 1 for w in scene.walls)
    assert params.mu.tolist() == [[0.5, 1.0], [1.0, 1.0]] and params.mu_roll.tolist() == [[0.0, 1.0], [1.0, 1.0]]
    assert params.kn.tolist() == [[1e5, 1e5], [1e5, 1e5]]
    for edit, message in (
            (("rolling sds 1e4 0 1.0", "rolling sds 1e4 0 1.0 twisting marshall"), "other models than 'contact.lammps'"),
            (("walls = \"hooke", "walls = \"hertz"), "other models than 'contact.lammps'"),
            (("walls = \"hooke 1e5 20", "walls = \"hooke -1e5 20"), "'contact.walls'")):
        with pytest.raises(config.ConfigError, match=message):
            config.build(config.validate(tomllib.loads(WALLS_TOML.replace(*edit))))
    free = WALLS_TOML.replace("[box]\nlower = [0.0, 0.0, 0.0]\nupper = [3.5, 3.5, 12.0]\n", "").replace(
        "seed = 1\n", "seed = 1\nperiodic = [4.0, 4.0, 12.0]\n")
    with pytest.raises(config.ConfigError, match="the scene has no walls; remove it"):
        config.build(config.validate(tomllib.loads(free)))
    # the command line's calibration fits one material: it refuses such a scene rather than drop the walls' values
    write_scene(tmp_path, text=WALLS_TOML)
    cal = tmp_path / "cal.toml"
    cal.write_text('scene = "scene.toml"\nobserved = "run/trajectory"\n[guess]\nmu = 0.3\n')
    rc, _, err = run_cli(capsys, "calibrate", str(cal))
    assert rc == 2 and "gives the walls their own coefficients ('contact.walls')" in err, err


def test_missing_scene_file_and_bad_sphere_file(tmp_path, capsys):
    rc, _, err = run_cli(capsys, "run", str(tmp_path / "nope.toml"))
    assert rc == 2 and "nope.toml: no such file" in err
    text = SCENE_TOML.format(steps=3000).replace("count = 30\nradius = [0.4, 0.5]", "file = 'spheres.csv'")
    path = write_scene(tmp_path, text=text)
    (tmp_path / "spheres.csv").write_text("x,y,z,size\n1,1,1,0.5\n")
    rc, _, err = run_cli(capsys, "run", str(path), "--out", str(tmp_path / "out"))
    assert rc == 2 and "'spheres.file' = 'spheres.csv': columns ['x', 'y', 'z', 'size']" in err, err


def test_spheres_from_a_file(tmp_path):
    a = np.array([[1.0, 1.0, 0.6, 0.5, 0.1, 0.0, 0.0], [2.5, 1.0, 0.6, 0.4, 0.0, 0.0, 0.0]])
    np.save(tmp_path / "spheres.npy", a)
    text = SCENE_TOML.format(steps=3000).replace("count = 30\nradius = [0.4, 0.5]", "file = 'spheres.npy'\ndensity = 2.0")
    c = config.validate(__import__("tomllib").loads(text), "scene.toml")
    scene, x, v, params = config.build(c, tmp_path)
    assert np.array_equal(x, a[:, :3]) and np.array_equal(v, a[:, 4:]) and np.array_equal(scene.radius, a[:, 3])
    np.testing.assert_allclose(scene.mass, 2.0 * 4 / 3 * np.pi * a[:, 3] ** 3, rtol=1e-15)
    assert len(scene.walls) == 5  # open box
    # dt is a fiftieth of the lightest pair's contact duration, which the restitution fixed at 0.01
    np.testing.assert_allclose(scene.dt, 0.02 * 0.01, rtol=1e-12)


def test_the_compiled_pair_kernel_is_a_physics_key():
    from jaxrot import compiled

    try:
        compiled._compiler()
    except compiled.KernelBuildError:
        pytest.skip("no C++ compiler to build the pair kernel")
    text = SCENE_TOML.format(steps=3000).replace("[output]", "[physics]\npair_kernel = 'cpu'\n[output]")
    c = config.validate(__import__("tomllib").loads(text), "scene.toml")
    scene, *_ = config.build(c, ".")
    assert scene.pair_kernel == "cpu"


# ---- running -----------------------------------------------------------------

def test_default_scene_prints_rate_and_energy_budget(tmp_path, capsys):
    out = tmp_path / "out"
    rc, text, err = run_cli(capsys, "run", "--spheres", "30", "--steps", "200", "--every", "100",
                            "--checkpoint-every", "100", "--out", str(out))
    assert rc == 0, err
    assert "particle-steps per second:" in text and "energy budget" in text and "dissipated" in text
    assert "particle-steps/s" in err  # the progress bar
    assert io.frame_steps(out / "trajectory", "extxyz") == io.frame_steps(out / "trajectory", "vtk") == [0, 100, 200]
    e = cli.read_energy(out / "energy.csv")
    assert e["step"].tolist() == [0, 100, 200]
    np.testing.assert_allclose(e["total"], e["kinetic"] + e["rotational"] + e["gravitational"] + e["elastic"],
                               rtol=1e-12)
    assert e["gravitational"][-1] < e["gravitational"][0]  # the spheres fell
    assert (out / "final.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _env(cache):
    env = dict(os.environ)
    # the killed and the resumed process share compiled code through jax's persistent cache
    env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def test_killed_and_resumed_run_loses_no_frames_and_is_bit_identical(tmp_path, capsys):
    steps = 6000
    scene = write_scene(tmp_path, steps)
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "jaxrot.cli", "run", str(scene), "--out", str(killed), "--quiet"],
                            env=_env(tmp_path / "cache"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen = []

    def kill_mid_run():
        # SIGKILL as soon as a checkpoint past the first segment is on disk
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with np.load(killed / "checkpoint.npz") as z:
                    step = int(z["step"])
            except Exception:  # not written yet
                step = 0
            if step >= 600:
                seen.append(step)
                break
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)

    watcher = threading.Thread(target=kill_mid_run)
    watcher.start()
    # meanwhile the uninterrupted run to compare with, through the driver of `jaxrot run`
    whole = tmp_path / "whole"
    cli.run_to_folder(SCENE, X0, V0, PARAMS, steps, whole, 200, 600, picture=False, progress=False)
    watcher.join()
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    assert seen and 600 <= seen[0] < steps  # killed mid-run

    # what the killed run left is readable: the checkpoint and every frame file
    state, _ = io.load_checkpoint(killed / "checkpoint.npz", SCENE, PARAMS)
    frames = io.frame_steps(killed / "trajectory", "vtk")
    assert frames[: int(state.step) // 200 + 1] == list(range(0, int(state.step) + 1, 200))
    for s in frames:
        io.read_vtk(io.frame_path(killed / "trajectory", s, "vtk"))
        io.read_extxyz(io.frame_path(killed / "trajectory", s, "extxyz"))

    # resume (the command line's --resume is tested below; here the same driver and Scene)
    cli.run_to_folder(SCENE, X0, V0, PARAMS, steps, killed, 200, 600, resume=True, picture=False, progress=False)
    expected = list(range(0, steps + 1, 200))
    assert io.frame_steps(killed / "trajectory", "vtk") == io.frame_steps(killed / "trajectory", "extxyz") == expected
    assert io.frame_steps(whole / "trajectory", "vtk") == expected
    # the ParaView index lists the frames of both processes, with their times
    assert read_pvd(killed / "trajectory" / "trajectory.pvd") == [(f"frame_{s:09d}.vtu", s * SCENE.dt) for s in expected]
    for a, b in zip(io.read_frames(killed / "trajectory", "vtk"), io.read_frames(whole / "trajectory", "vtk")):
        for key in ("x", "v", "omega", "q"):
            assert np.array_equal(a[key], b[key]), (a["step"], key)
    assert (killed / "energy.csv").read_text() == (whole / "energy.csv").read_text()
    with np.load(killed / "checkpoint.npz") as k, np.load(whole / "checkpoint.npz") as w:
        for key in ("x", "v", "q", "omega", "force", "torque", "step", "neighbors_idx"):
            assert np.array_equal(k[key], w[key]), key
    assert not list(killed.glob(".*.tmp*")) and not list((killed / "trajectory").glob(".*.tmp*"))


def _scene_of(path):
    return config.build(config.load(path), path.parent, path)[0]


def test_resume_errors_name_the_file(tmp_path, capsys):
    # --resume through the command line: missing, corrupt checkpoints
    scene = write_scene(tmp_path, 600)
    rc, _, err = run_cli(capsys, "run", str(scene), "--out", str(tmp_path / "empty"), "--resume", "--quiet")
    assert rc == 2 and "empty/checkpoint.npz does not exist" in err
    out = tmp_path / "corrupt"
    out.mkdir()
    (out / "checkpoint.npz").write_bytes(b"PK\x03\x04 truncated")
    rc, _, err = run_cli(capsys, "run", str(scene), "--out", str(out), "--resume", "--quiet")
    assert rc == 2 and "corrupt/checkpoint.npz is not a readable jaxrot checkpoint" in err and "Traceback" not in err


def test_bench_prints_particle_steps_per_second(capsys):
    rc, text, err = run_cli(capsys, "bench", "--per-side", "3", "--seconds", "0.2", "--chunk", "50")
    assert rc == 0, err
    # 4 x 3^3 spheres on an fcc lattice at spacing 0.99 diameters: each touches its 12 neighbours
    assert "dense periodic fcc packing: 108 spheres, 12.00 contacts per sphere at the start" in text
    rate = float(text.split("particle-steps per second: ")[1].split()[0].replace(",", ""))
    assert rate > 0


# ---- calibrate -----------------------------------------------------------------

def test_calibrate_validates_its_file(tmp_path, capsys):
    write_scene(tmp_path)
    cal = tmp_path / "cal.toml"
    cal.write_text('scene = "scene.toml"\nobserved = "run/trajectory"\n[guess]\nfriction = 0.3\n')
    rc, _, err = run_cli(capsys, "calibrate", str(cal))
    assert rc == 2 and f"{cal}: unknown key 'guess.friction'" in err and "k_n, gamma_n, gamma_t, mu" in err, err
    cal.write_text('scene = "other.toml"\nobserved = "run/trajectory"\n[guess]\nmu = 0.3\n')
    rc, _, err = run_cli(capsys, "calibrate", str(cal))
    assert rc == 2 and "'scene' = 'other.toml'" in err and "does not exist" in err
    cal.write_text('scene = "scene.toml"\nobserved = "run/trajectory"\nmax_iter = 0\n[guess]\nmu = 0.3\n')
    rc, _, err = run_cli(capsys, "calibrate", str(cal))
    assert rc == 2 and "'max_iter' = 0 (int): Input should be greater than 0" in err
    cal.write_text('scene = "scene.toml"\nobserved = "run/trajectory"\n[guess]\nmu = 0.3\n')
    rc, _, err = run_cli(capsys, "calibrate", str(cal))
    assert rc == 2 and "holds no frame_*.vtu frames" in err


def test_calibrate_says_when_calibration_is_not_available(tmp_path, capsys, monkeypatch):
    write_scene(tmp_path)
    (tmp_path / "run" / "trajectory").mkdir(parents=True)
    (tmp_path / "run" / "trajectory" / "frame_000000000.vtu").write_text("")
    cal = tmp_path / "cal.toml"
    cal.write_text('scene = "scene.toml"\nobserved = "run/trajectory"\n[guess]\nmu = 0.3\n')
    monkeypatch.setattr(cli, "_calibrate_module", lambda: None)
    rc, _, err = run_cli(capsys, "calibrate", str(cal))
    assert rc == cli.EXIT_NOT_AVAILABLE and "is valid, but calibration is not available yet" in err


# A sphere launched down a 20° incline slides (Coulomb branch, where the force depends on mu)
# for about 0.25 s and then approaches rolling (viscous branch, gamma_t): its velocity and spin
# pin both (the incline case of tests/test_calibrate.py, here through files and the command line).
INCLINE_R, INCLINE_M, INCLINE_K = 0.5, 1.0, 1e4
INCLINE_THETA = np.radians(20.0)
INCLINE_NORMAL = np.array([np.sin(INCLINE_THETA), 0.0, np.cos(INCLINE_THETA)])
INCLINE_TRUE = {"mu": 0.3, "gamma_t": 5.0}
INCLINE_TOML = """\
gravity = [0.0, 0.0, -9.81]

[[planes]]
point = [0.0, 0.0, 0.0]
normal = [{n[0]!r}, 0.0, {n[2]!r}]

[spheres]
file = "sphere.csv"
density = {density!r}

[contact]
k_n = {k!r}
gamma_n = {gamma_n!r}
gamma_t = {gamma_t!r}
mu = {mu!r}

[time]
dt = {dt!r}
steps = 1000

[physics]
orientation = "exponential"

[output]
every = 10
checkpoint_every = 1000
formats = ["vtk"]
picture = false
"""


def write_incline(folder):
    """The scene file (true mu, gamma_t) and its sphere file: at rest on the incline, moving 2 m/s downhill."""
    folder = pathlib.Path(folder)
    overlap = INCLINE_M * 9.81 * INCLINE_NORMAL[2] / INCLINE_K
    x = (INCLINE_R - overlap) * INCLINE_NORMAL
    v = 2.0 * np.array([np.cos(INCLINE_THETA), 0.0, -np.sin(INCLINE_THETA)])
    (folder / "sphere.csv").write_text("x,y,z,radius,vx,vy,vz\n" + ",".join(repr(float(a)) for a in (*x, INCLINE_R, *v)) + "\n")
    t_c = np.pi * np.sqrt(INCLINE_M / INCLINE_K)
    text = INCLINE_TOML.format(n=INCLINE_NORMAL.tolist(), density=float(INCLINE_M / (4 / 3 * np.pi * INCLINE_R**3)),
                               k=INCLINE_K, gamma_n=float(np.sqrt(INCLINE_K * INCLINE_M)), dt=float(t_c / 50),
                               **INCLINE_TRUE)
    path = folder / "incline.toml"
    path.write_text(text)
    return path


def test_calibrate_recovers_mu_and_gamma_t_from_a_run(tmp_path, capsys):
    scene = write_incline(tmp_path)
    rc, _, err = run_cli(capsys, "run", str(scene), "--out", str(tmp_path / "observed"), "--quiet")
    assert rc == 0, err
    assert io.frame_steps(tmp_path / "observed" / "trajectory", "vtk") == list(range(0, 1001, 10))
    guess = {"mu": 0.2, "gamma_t": 7.0}  # 33% and 40% off
    cal = tmp_path / "calibration.toml"
    cal.write_text('scene = "incline.toml"\nobserved = "observed/trajectory"\nfields = ["v", "omega"]\n'
                   f"max_iter = 40\n[guess]\nmu = {guess['mu']}\ngamma_t = {guess['gamma_t']}\n")
    out = tmp_path / "fit"
    rc, text, err = run_cli(capsys, "calibrate", str(cal), "--out", str(out))
    assert rc == 0, err
    # the printed table: name, guess, fitted, std error, scene-file value
    rows = {line.split()[0]: [float(a) for a in line.split()[1:]] for line in text.splitlines()
            if line.split() and line.split()[0] in guess}
    for name, true in INCLINE_TRUE.items():
        g, fitted, std, scene_value = rows[name]
        assert g == guess[name] and scene_value == true
        assert abs(fitted / true - 1) < 0.01, (name, fitted, text)
        assert 0 <= std < 1e-3 * true  # noise-free data: the residuals, and so the standard errors, are ~0
    summary = json.loads((out / "calibration.json").read_text())
    assert summary["converged"] and summary["frames"] == 100 and summary["fields"] == ["v", "omega"]
    for name, true in INCLINE_TRUE.items():
        assert summary["fitted"][name] == pytest.approx(true, rel=0.01)
        assert summary["fitted"][name] == pytest.approx(rows[name][1], rel=1e-8)  # printed with 9 digits
    assert 0.2 < summary["sliding_fraction"] < 0.8  # the data slide and stick: both are identifiable
    history = np.genfromtxt(out / "calibration.csv", delimiter=",", names=True)
    assert history.dtype.names == ("iteration", "loss", "mu", "gamma_t")
    assert history["mu"][0] == pytest.approx(guess["mu"]) and history["gamma_t"][0] == pytest.approx(guess["gamma_t"])
    assert history["loss"].min() < 1e-8 * history["loss"][0]
    assert (out / "calibration.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_calibrate_refuses_frames_of_another_scene(tmp_path, capsys):
    write_scene(tmp_path, 600)
    traj = tmp_path / "run" / "trajectory"
    traj.mkdir(parents=True)
    cal = tmp_path / "cal.toml"
    cal.write_text('scene = "scene.toml"\nobserved = "run/trajectory"\n[guess]\nmu = 0.3\n')

    def frame(step, n):
        return {"step": step, "x": X0[:n], "v": V0[:n], "omega": 0 * X0[:n], "q": np.tile([1.0, 0, 0, 0], (n, 1)),
                "radius": SCENE.radius[:n], "mass": SCENE.mass[:n]}

    for step in (0, 10, 30):  # uneven
        io.write_vtk(io.frame_path(traj, step, "vtk"), SCENE, frame(step, 30))
    rc, _, err = run_cli(capsys, "calibrate", str(cal))
    assert rc == 2 and "must be at least two, evenly spaced (they are at steps [0, 10, 30])" in err, err
    for step in (0, 10, 20, 30):  # even, but 3 spheres where the scene has 30
        io.write_vtk(io.frame_path(traj, step, "vtk"), SCENE, frame(step, 3))
    rc, _, err = run_cli(capsys, "calibrate", str(cal))
    assert rc == 2 and "the frames hold 3 spheres that are not the 30 spheres (radii) of the scene" in err, err
