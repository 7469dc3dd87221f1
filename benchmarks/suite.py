"""Benchmark suite: jaxrot against LAMMPS gran/hooke on identical scenes (issue 5).

Scenes (all: diameter d = 1, m = 1, k_n = 1e5, gamma_n = gamma_t = 5 (force per
unit velocity; e = 0.966), mu = 0.5, dt = t_c/50, skin 0.1, fixed seeds)
    S1  dense periodic fcc packing, nearest-neighbour distance 0.99 d (12
        contacts per sphere), v ~ N(0, 0.01), omega ~ N(0, 0.02).
    S2  granular gas, packing fraction 0.3 in a periodic box: a simple-cubic
        lattice of edge (pi/6/0.3)^(1/3) d, every coordinate jittered by at most
        0.45 (edge - d) so no two spheres overlap; v ~ N(0, 1), omega ~ N(0, 1).
    S3  settling under gravity (0, 0, -9.81) in a closed box (6 walls,
        free space): simple-cubic lattice of edge 1.1 d, 2 d of head-room above;
        v ~ N(0, 0.1).  jaxrot only: the LAMMPS peer has no walls.
    S4  reverse-mode gradient: jax.grad over ContactParams (k_n, gamma_n,
        gamma_t, mu) of the final kinetic + rotational energy of
        jaxrot.rollout(scene, S1 state, params, n) (checkpoint=None), timed
        against the forward rollout of the same length in the same round.
        jaxrot only (LAMMPS has no gradient).
Sizes: 1k, 4k, 32k, 108k (S1: fcc n_cells 6, 10, 20, 30 = 864, 4000, 32000,
108000 spheres; S2, S3: 10^3, 16^3, 32^3, 48^3 = 1000, 4096, 32768, 110592).

Codes: jaxrot twice, with the pure-JAX pair forces (`Scene(pair_kernel="jax")`,
the GPU's path; configurations jaxrot-<dtype>) and with the compiled pair kernel
(`pair_kernel="cpu"`, jaxrot.compiled; jaxrot_cpu-<dtype>), which the default
`pair_kernel="auto"` takes for these scenes on a CPU; `--kernels` picks.

How it measures
    * One fresh child process per (scene, size, code, dtype): jaxrot runs in a
      long-lived worker (`--worker`, float64 with `--x64`) that builds its
      scene, compiles (the first `jaxrot.run`, reported apart as compile +
      first run) and then times one repetition per request; every LAMMPS
      repetition is a fresh process (`run_lammps`, 1 thread or `-sf omp -pk
      omp 2` with OMP_WAIT_POLICY=PASSIVE) behind a small wrapper child that
      reports the LAMMPS process's max RSS.
    * Repetitions are interleaved: round r times every configuration once, in
      an order rotated each round, all from the same initial state for the
      same number of steps; ratios jaxrot/LAMMPS are taken within a round.
    * jaxrot timing: `jaxrot.run(scene, state0, params, n, chunk_steps=n)`
      blocked on x (the user's driver: neighbour updates with rebuild when the
      skin is half used, as LAMMPS' `neigh_modify every 1 check yes`).
      LAMMPS timing: its `run n` only (setup outside), `run_lammps`' wall_s.
    * Peak memory: max RSS of each child (os.wait4 for jaxrot workers,
      RUSAGE_CHILDREN in the LAMMPS wrapper); jaxrot bytes per sphere =
      (peak RSS - RSS after importing jax and jaxrot) / N.
    * Before timing: a float64 agreement check, S1 and S2 at 1k, 100 steps,
      jaxrot vs LAMMPS (1 thread): contacts per sphere, kinetic and
      rotational energy, max |dx|, |dv|, |d omega|.

Run:  python benchmarks/suite.py                        (1k, 4k, 32k; all scenes)
      python benchmarks/suite.py --sizes 1k,4k,32k,108k --scenes S1,S2 --reps 5
      python benchmarks/suite.py --quick                (1k, S1+S2, float32, 3 reps, < 2 min)
Writes benchmarks/results/suite.{md,json} (--quick: $TMPDIR/suite_quick/ unless --out).
"""

import argparse
import datetime
import hashlib
import json
import re
import math
import os
import pathlib
import pickle
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "peer"))

K_N, GAMMA_N, GAMMA_T, MU = 1e5, 5.0, 5.0, 0.5
RADIUS, MASS, SKIN = 0.5, 1.0, 0.1
M_EFF = MASS * MASS / (MASS + MASS)
T_C = math.pi / math.sqrt(K_N / M_EFF - (GAMMA_N / (2 * M_EFF)) ** 2)  # = jaxrot.contact_duration
DT = T_C / 50
GRAVITY = (0.0, 0.0, -9.81)
# Pinned, not left to jaxrot's defaults (which change): the same integrator as LAMMPS' velocity Verlet
# (the dashpot and friction see v(t + dt/2), omega(t + dt/2)), LAMMPS' unclamped gran/hooke normal force.
SCENE_OPTIONS = dict(damping_velocity="half_step", clamp_normal=False, friction=True, orientation="lecture",
                     contact_arm="radius")

SIZES = ("1k", "4k", "32k", "108k")
FCC_CELLS = {"1k": 6, "4k": 10, "32k": 20, "108k": 30}
CUBE_SIDE = {"1k": 10, "4k": 16, "32k": 32, "108k": 48}
SCENES = ("S1", "S2", "S3", "S4")
LAMMPS_SCENES = ("S1", "S2")  # the peer has no walls (S3) and no gradients (S4)
# particle-steps per timed repetition: steps = max(MIN_STEPS, PS / N)
PS_PER_REP = {"S1": 2.0e6, "S2": 4.0e6, "S3": 2.0e6, "S4": 2.0e5}
MIN_STEPS = 10
STATIC_NOTE = "S3 and S4 in LAMMPS: the peer has no walls; LAMMPS has no gradients"
DESCRIPTION = {
    "S1": "dense periodic fcc, spacing 0.99 d",
    "S2": "granular gas, packing fraction 0.3, periodic",
    "S3": "settling under gravity, closed box (6 walls)",
    "S4": "grad of rollout over ContactParams (S1 state)",
}


# ---------------------------------------------------------------- scenes (numpy only)

def make_scene(name, size):
    """The initial state and scene description as numpy arrays (deterministic, shared by both codes)."""
    if name in ("S1", "S4"):
        from fcc import fcc_lattice

        x, box = fcc_lattice(FCC_CELLS[size], 0.99 * 2 * RADIUS)
        rng = np.random.default_rng(12345)
        v = rng.normal(0.0, 0.01, x.shape)
        omega = rng.normal(0.0, 0.02, x.shape)
        return dict(x=x, v=v, omega=omega, box=box, walls=None, gravity=None)
    side = CUBE_SIDE[size]
    idx = np.arange(side)
    grid = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3).astype(float)
    if name == "S2":
        d = 2 * RADIUS
        edge = d * (math.pi / 6 / 0.3) ** (1 / 3)  # one sphere per cube: phi = (pi/6) d^3 / edge^3
        rng = np.random.default_rng(2024)
        jitter = 0.45 * (edge - d)  # |dx_axis| <= 2 jitter < edge - d: no overlap
        x = (grid + 0.5) * edge + rng.uniform(-jitter, jitter, grid.shape)
        v = rng.normal(0.0, 1.0, x.shape)
        omega = rng.normal(0.0, 1.0, x.shape)
        return dict(x=x, v=v, omega=omega, box=np.full(3, side * edge), walls=None, gravity=None)
    if name == "S3":
        edge = 1.1 * 2 * RADIUS
        rng = np.random.default_rng(7)
        x = (grid + 0.5) * edge
        v = rng.normal(0.0, 0.1, x.shape)
        omega = np.zeros_like(x)
        upper = np.array([side * edge, side * edge, side * edge + 2.0])
        return dict(x=x, v=v, omega=omega, box=None, walls=(np.zeros(3), upper), gravity=GRAVITY)
    raise ValueError(f"scene = {name!r}; choose one of {SCENES}.")


def n_steps_for(name, n):
    return max(MIN_STEPS, int(round(PS_PER_REP[name] / n)))


# ---------------------------------------------------------------- provenance

def code_version():
    """Which jaxrot was measured: git HEAD, uncommitted changes under jaxrot/, a hash of the imported sources."""
    import jaxrot

    pkg = pathlib.Path(jaxrot.__file__).parent
    digest = hashlib.sha256(b"".join(f.read_bytes() for f in sorted(pkg.glob("*.py")))).hexdigest()[:12]
    git = lambda *a: subprocess.run(["git", "-C", str(pkg.parent), *a], capture_output=True, text=True).stdout.strip()
    dirty = git("status", "--porcelain", "--", "jaxrot").split("\n")
    return {"git_head": git("rev-parse", "--short", "HEAD"),
            "jaxrot_uncommitted": [d for d in dirty if d], "jaxrot_sources_sha256": digest}


def machine_info():
    from machine import cpu_model

    model = cpu_model()
    mem = "?"
    try:
        mem = f"{int(open('/proc/meminfo').readline().split()[1]) / 2**20:.1f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    out = subprocess.run([sys.executable, "-c", "import jax, jaxlib; print(jax.__version__, jaxlib.__version__, "
                          "jax.default_backend())"], capture_output=True, text=True).stdout.split()
    return {"cpu_model": model, "os_cpu_count": os.cpu_count(),
            "sched_affinity": len(os.sched_getaffinity(0)), "memory": mem,
            "jax": out[0] if out else "?", "jaxlib": out[1] if len(out) > 1 else "?",
            "backend": out[2] if len(out) > 2 else "?", "python": platform.python_version()}


def load_average():
    return [round(a, 2) for a in os.getloadavg()]


# ---------------------------------------------------------------- jaxrot worker (child process)

class _Worker:
    """Inside the child: one scene, one dtype; answers JSON requests on a private copy of stdout."""

    def __init__(self, out):
        import jax

        import jaxrot

        self.jax, self.jaxrot, self.out = jax, jaxrot, out
        jax.numpy.zeros(1).block_until_ready()  # backend initialised before the baseline RSS
        self.rss_baseline_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        self.code = code_version()

    def setup(self, scene, size, dtype, n_steps, pair_kernel="jax"):
        jax, jaxrot = self.jax, self.jaxrot
        self.name, self.n_steps, self.dtype = scene, n_steps, np.dtype(dtype)
        s = make_scene(scene, size)
        n = len(s["x"])
        walls = jaxrot.box_walls(*s["walls"]) if s["walls"] is not None else ()
        self.scene = jaxrot.Scene(np.full(n, RADIUS), np.full(n, MASS), box=s["box"], walls=walls,
                                  gravity=s["gravity"], dt=DT, skin=SKIN, pair_kernel=pair_kernel,
                                  **SCENE_OPTIONS)
        self.params = jaxrot.ContactParams(k_n=K_N, gamma_n=GAMMA_N, gamma_t=GAMMA_T, mu=MU)
        x, v, omega = (np.asarray(s[k], self.dtype) for k in ("x", "v", "omega"))
        self.state0 = self.scene.init(x, v, omega, params=self.params)
        assert self.state0.x.dtype == self.dtype, (self.state0.x.dtype, self.dtype)
        cap0 = int(self.state0.neighbors.idx.shape[1])
        t = time.perf_counter()
        if scene == "S4":
            p = self.params.astype(self.dtype)

            def objective(params, state):
                final = jaxrot.rollout(self.scene, state, params, n_steps)
                e = jaxrot.energy(self.scene, final)
                return e["kinetic"] + e["rotational"]

            self.forward = jax.jit(objective)
            self.grad = jax.jit(jax.grad(objective))
            self.params = p
            self.forward(p, self.state0).block_until_ready()
            compile_forward = time.perf_counter() - t
            t = time.perf_counter()
            g = self.grad(p, self.state0)
            jax.block_until_ready(g)
            compile_grad = time.perf_counter() - t
            final = jaxrot.rollout(self.scene, self.state0, p, n_steps)
            self.final = final
            return {"n": n, "compile_plus_first_run_s": compile_forward, "state_bytes_per_sphere": self.state_bytes() / n, "grad_compile_plus_first_run_s": compile_grad,
                    "neighbor_capacity": cap0, "grad": {k: float(getattr(g, k)) for k in ("k_n", "gamma_n", "gamma_t", "mu")},
                    "error": int(final.error)}
        final = jaxrot.run(self.scene, self.state0, self.params, n_steps, chunk_steps=n_steps)
        final.x.block_until_ready()
        first = time.perf_counter() - t
        # A list that overflowed was grown and the chunk recomputed; start the reps from the grown list
        # so that no repetition pays for regrowth (and recompilation).
        grown = 0
        while int(final.neighbors.idx.shape[1]) > int(self.state0.neighbors.idx.shape[1]) and grown < 4:
            from jaxrot.simulate import grow_neighbors

            grown += 1
            extra = int(final.neighbors.idx.shape[1]) - int(self.state0.neighbors.idx.shape[1]) + 4 * grown
            self.state0 = grow_neighbors(self.scene, self.state0, extra)
            final = jaxrot.run(self.scene, self.state0, self.params, n_steps, chunk_steps=n_steps)
            final.x.block_until_ready()
        self.final = final
        return {"n": n, "compile_plus_first_run_s": first, "state_bytes_per_sphere": self.state_bytes() / n, "neighbor_capacity_initial": cap0,
                "neighbor_capacity": int(self.state0.neighbors.idx.shape[1]), "regrown": grown,
                "error": int(final.error)}

    def state_bytes(self):
        """Bytes of every array in the initial State (positions, velocities, neighbour list, ...)."""
        return sum(int(a.nbytes) for a in self.jax.tree_util.tree_leaves(self.state0) if hasattr(a, "nbytes"))

    def rep(self):
        jax, jaxrot = self.jax, self.jaxrot
        if self.name == "S4":
            t = time.perf_counter()
            self.forward(self.params, self.state0).block_until_ready()
            t_fwd = time.perf_counter() - t
            t = time.perf_counter()
            jax.block_until_ready(self.grad(self.params, self.state0))
            return {"s": t_fwd, "grad_s": time.perf_counter() - t}
        t = time.perf_counter()
        final = jaxrot.run(self.scene, self.state0, self.params, self.n_steps, chunk_steps=self.n_steps)
        final.x.block_until_ready()
        dt = time.perf_counter() - t
        self.final = final
        return {"s": dt}

    def finish(self, dump=None):
        jaxrot = self.jaxrot
        final, s0 = self.final, self.state0
        m = np.full(self.scene.n, MASS)
        ke = lambda st: float(0.5 * np.sum(m * np.sum(np.asarray(st.v, float) ** 2, axis=1)))
        re = lambda st: float(0.5 * np.sum(0.4 * m * RADIUS**2 * np.sum(np.asarray(st.omega, float) ** 2, axis=1)))
        out = {
            "code": self.code, "error": int(final.error), "step": int(final.step),
            "finite": bool(np.all(np.isfinite(np.asarray(final.x)))),
            "contacts_per_sphere_start": float(jaxrot.contacts_per_sphere(self.scene, s0)),
            "contacts_per_sphere_end": float(jaxrot.contacts_per_sphere(self.scene, final)),
            "kinetic_energy_start": ke(s0), "rotational_energy_start": re(s0),
            "kinetic_energy": ke(final), "rotational_energy": re(final),
            "rss_baseline_kib": self.rss_baseline_kib,
        }
        if dump:
            np.savez(dump, x=np.asarray(final.x, float), v=np.asarray(final.v, float),
                     omega=np.asarray(final.omega, float))
        return out

    def serve(self):
        for line in sys.stdin:
            req = json.loads(line)
            cmd = req.pop("cmd")
            try:
                ans = getattr(self, cmd)(**req)
                ans = {"ok": True, **ans}
            except Exception as e:  # reported to the parent, which raises
                import traceback

                ans = {"ok": False, "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
            self.out.write(json.dumps(ans) + "\n")
            self.out.flush()
            if cmd == "finish":
                return


def worker_main(x64):
    out = os.fdopen(os.dup(1), "w")  # the protocol channel; anything else printed goes to stderr
    os.dup2(2, 1)
    if x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    _Worker(out).serve()


class JaxrotProcess:
    """Parent side of one jaxrot worker."""

    def __init__(self, dtype):
        cmd = [sys.executable, os.path.abspath(__file__), "--worker"] + (["--x64"] if dtype == "float64" else [])
        self.log = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, text=True)

    def ask(self, cmd, **kw):
        self.proc.stdin.write(json.dumps({"cmd": cmd, **kw}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            self.log.seek(0)
            raise RuntimeError(f"jaxrot worker died during {cmd!r}:\n{self.log.read()[-4000:]}")
        ans = json.loads(line)
        if not ans.pop("ok"):
            raise RuntimeError(f"jaxrot worker failed in {cmd!r}: {ans['error']}\n{ans['traceback']}")
        return ans

    def close(self, **kw):
        ans = self.ask("finish", **kw)
        self.proc.stdin.close()
        _, status, usage = os.wait4(self.proc.pid, 0)
        self.proc.returncode = os.waitstatus_to_exitcode(status)
        ans["peak_rss_kib"] = usage.ru_maxrss
        return ans


# ---------------------------------------------------------------- LAMMPS (wrapper child per repetition)

def lammps_child_main(job_path, out_path):
    from lammps_peer import run_lammps

    with open(job_path, "rb") as f:
        job = pickle.load(f)
    res = run_lammps(**job)
    res["peak_rss_kib"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # the only child: LAMMPS
    with open(out_path, "wb") as f:
        pickle.dump(res, f)


def run_lammps_measured(scene_arrays, n_steps, threads):
    s = scene_arrays
    n = len(s["x"])
    job = dict(x=s["x"], v=s["v"], omega=s["omega"], radius=np.full(n, RADIUS), mass=np.full(n, MASS), box=s["box"],
               k_n=K_N, gamma_n=GAMMA_N, gamma_t=GAMMA_T, mu=MU, dt=DT, skin=SKIN, n_steps=n_steps,
               threads=threads, gravity=s["gravity"], python=sys.executable)
    with tempfile.TemporaryDirectory(prefix="suite_lammps_") as tmp:
        jp, op = os.path.join(tmp, "job.pkl"), os.path.join(tmp, "out.pkl")
        with open(jp, "wb") as f:
            pickle.dump(job, f)
        proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--lammps-child", jp, op],
                              capture_output=True, text=True)
        if proc.returncode:
            raise RuntimeError(f"LAMMPS wrapper failed:\n{proc.stderr[-4000:]}")
        with open(op, "rb") as f:
            return pickle.load(f)


# ---------------------------------------------------------------- agreement check

def agreement(scene, size, n_steps=100, pair_kernel="jax"):
    s = make_scene(scene, size)
    n = len(s["x"])
    w = JaxrotProcess("float64")
    info = w.ask("setup", scene=scene, size=size, dtype="float64", n_steps=n_steps, pair_kernel=pair_kernel)
    with tempfile.TemporaryDirectory() as tmp:
        dump = os.path.join(tmp, "final.npz")
        j = w.close(dump=dump)
        with np.load(dump) as f:
            jx, jv, jw = f["x"], f["v"], f["omega"]
    lam = run_lammps_measured(s, n_steps, 1)
    box = s["box"]
    dx = jx - lam["x"]
    dx -= box * np.round(dx / box)
    rel = lambda a, b: abs(a - b) / abs(b)
    out = {
        "scene": scene, "size": size, "n": n, "n_steps": n_steps, "dtype": "float64", "lammps_threads": 1,
        "pair_kernel": pair_kernel,
        "jaxrot_error": j["error"], "code": j["code"],
        "contacts_per_sphere": {"jaxrot": j["contacts_per_sphere_end"], "lammps": lam["contacts_per_sphere"]},
        "kinetic_energy": {"jaxrot": j["kinetic_energy"], "lammps": lam["kinetic_energy"],
                           "start": j["kinetic_energy_start"]},
        "rotational_energy": {"jaxrot": j["rotational_energy"], "lammps": lam["rotational_energy"],
                              "start": j["rotational_energy_start"]},
        "rel_diff_kinetic": rel(j["kinetic_energy"], lam["kinetic_energy"]),
        "rel_diff_rotational": rel(j["rotational_energy"], lam["rotational_energy"]),
        "max_abs_dx": float(np.abs(dx).max()), "max_abs_dv": float(np.abs(jv - lam["v"]).max()),
        "max_abs_domega": float(np.abs(jw - lam["omega"]).max()),
        "max_abs_v": float(np.abs(lam["v"]).max()), "max_abs_omega": float(np.abs(lam["omega"]).max()),
        "lammps_version": lam["lammps_version"], "neighbor_capacity": info["neighbor_capacity"],
    }
    return out


# ---------------------------------------------------------------- one (scene, size)

def summarize_times(ts, n, n_steps):
    med = statistics.median(ts)
    return {"times_s": ts, "median_s_per_step": med / n_steps, "min_s_per_step": min(ts) / n_steps,
            "max_s_per_step": max(ts) / n_steps, "particle_steps_per_s": n * n_steps / med,
            "particle_steps_per_s_min": n * n_steps / max(ts), "particle_steps_per_s_max": n * n_steps / min(ts)}


def jaxrot_config(pair_kernel, dtype):
    """Configuration names: jaxrot-float32 (pure-JAX pair forces), jaxrot_cpu-float32 (the compiled kernel)."""
    return ("jaxrot" if pair_kernel == "jax" else f"jaxrot_{pair_kernel}") + f"-{dtype}"


def bench(scene, size, reps, dtypes, log, kernels=("jax",)):
    s = make_scene(scene, size)
    n = len(s["x"])
    n_steps = n_steps_for(scene, n)
    variants = {jaxrot_config(k, d): (k, d) for k in kernels for d in dtypes}
    configs = list(variants)
    if scene in LAMMPS_SCENES:
        configs += ["lammps-1t", "lammps-2t"]
    res = {"scene": scene, "size": size, "n": n, "n_steps_per_rep": n_steps, "reps": reps,
           "description": DESCRIPTION[scene], "load_start": load_average(), "configs": {}}
    workers = {}
    for c, (k, d) in variants.items():
        log(f"  {scene} {size}: {c} compile ...")
        w = JaxrotProcess(d)
        setup = w.ask("setup", scene=scene, size=size, dtype=d, n_steps=n_steps, pair_kernel=k)
        if setup["error"]:
            raise RuntimeError(f"{scene} {size} {c}: jaxrot run raised error flags {setup['error']}")
        workers[c] = w
        res["configs"][c] = {"setup": setup, "pair_kernel": k, "times_s": [], "grad_times_s": []}
    for c in configs:
        if c.startswith("lammps"):
            res["configs"][c] = {"times_s": [], "peak_rss_kib": [], "cpu_s": [], "contacts_per_sphere_end": None}
    rounds = []
    t_bench = time.perf_counter()
    for r in range(reps):
        order = configs[r % len(configs):] + configs[: r % len(configs)]
        this = {}
        for c in order:
            if c in workers:
                ans = workers[c].ask("rep")
                res["configs"][c]["times_s"].append(ans["s"])
                if "grad_s" in ans:
                    res["configs"][c]["grad_times_s"].append(ans["grad_s"])
                this[c] = ans
            else:
                lam = run_lammps_measured(s, n_steps, 1 if c == "lammps-1t" else 2)
                cr = res["configs"][c]
                cr["times_s"].append(lam["wall_s"])
                cr["cpu_s"].append(lam["cpu_s"])
                cr["peak_rss_kib"].append(lam["peak_rss_kib"])
                cr["contacts_per_sphere_end"] = lam["contacts_per_sphere"]
                cr["kinetic_energy"], cr["rotational_energy"] = lam["kinetic_energy"], lam["rotational_energy"]
                cr["lammps_version"] = lam["lammps_version"]
                this[c] = {"s": lam["wall_s"]}
        rounds.append({c: a["s"] for c, a in this.items()})
        log(f"    round {r + 1}/{reps}: " + ", ".join(f"{c} {1e3 * a['s'] / n_steps:.2f} ms/step" for c, a in this.items()))
    for c, w in workers.items():
        fin = w.close()
        cr = res["configs"][c]
        cr.update(fin)
        cr["bytes_per_sphere"] = 1024 * (fin["peak_rss_kib"] - fin["rss_baseline_kib"]) / n
        if fin["error"] or not fin["finite"]:
            raise RuntimeError(f"{scene} {size} {c}: final state error {fin['error']}, finite {fin['finite']}")
    for c in configs:
        cr = res["configs"][c]
        cr.update(summarize_times(cr["times_s"], n, n_steps))
        if c.startswith("lammps"):
            cr["peak_rss_kib"] = max(cr["peak_rss_kib"])
            cr["cores_used"] = statistics.median(cpu / t for cpu, t in zip(cr["cpu_s"], cr["times_s"]))
        elif cr.get("grad_times_s"):
            cr["grad_median_s"] = statistics.median(cr["grad_times_s"])
            ratios = [g / f for g, f in zip(cr["grad_times_s"], cr["times_s"])]
            cr["grad_over_forward"] = {"median": statistics.median(ratios), "min": min(ratios), "max": max(ratios)}
    # speed ratios jaxrot / LAMMPS (= t_LAMMPS / t_jaxrot) within each round
    ratios = {}
    for j in (c for c in configs if c.startswith("jaxrot")):
        for l in (c for c in configs if c.startswith("lammps")):
            rs = [rd[l] / rd[j] for rd in rounds]
            ratios[f"{j}/{l}"] = {"median": statistics.median(rs), "min": min(rs), "max": max(rs)}
    res["speed_ratios"] = ratios
    res["rounds"] = rounds
    res["load_end"] = load_average()
    res["rounds_wall_s"] = time.perf_counter() - t_bench
    return res


# ---------------------------------------------------------------- report

def exponents(results):
    """log-log slope of median time per step against N, from 4k up, per (scene, config)."""
    out = {}
    by = {}
    for r in results:
        if r["size"] == "1k":
            continue
        for c, cr in r["configs"].items():
            by.setdefault((r["scene"], c), []).append((r["n"], cr["median_s_per_step"]))
            if cr.get("grad_median_s"):
                by.setdefault((r["scene"], c + " grad"), []).append((r["n"], cr["grad_median_s"] / r["n_steps_per_rep"]))
    for (scene, c), pts in by.items():
        if len(pts) >= 2:
            ln, lt = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
            slope = float(np.polyfit(ln, lt, 1)[0])
            out[f"{scene} {c}"] = {"exponent": slope, "n": [p[0] for p in pts]}
    return out


def write_report(path_md, path_json, data):
    (path_json).write_text(json.dumps(data, indent=1, default=float))
    info, results = data["machine"], data["results"]
    codes = {json.dumps(v, sort_keys=True) for v in data["code_versions"]}
    L = ["# jaxrot vs LAMMPS gran/hooke: benchmark suite", "",
         f"Produced by: `{data['command']}`", "",
         f"Machine: {info['cpu_model']}, os.cpu_count() = {info['os_cpu_count']} (affinity {info['sched_affinity']}), "
         f"{info['memory']} RAM; jax {info['jax']}, jaxlib {info['jaxlib']} ({info['backend']}); LAMMPS "
         f"{data.get('lammps_version', '?')} (PyPI wheel); Python {info['python']}.",
         f"Started {data['started']}, finished {data.get('finished', '(running)')}. **The machine is shared** with "
         f"other developers' jobs: load average (1, 5, 15 min) at start {data['load_start']}, at end "
         f"{data.get('load_end', '?')} on {info['os_cpu_count']} cores, so absolute numbers are noisy; the ratios "
         "are taken within one round (every configuration timed once per round, order rotated).", ""]
    for e in data.get("earlier_runs", []):
        L.insert(3, f"Appended to the results of an earlier run: `{e['command']}` (started {e['started']}, finished "
                    f"{e['finished']}, load average at start {e['load_start']}, at end {e['load_end']}); each "
                    "(scene, size) below was measured in one run, with its own load average in suite.json.")
        L.insert(4, "")
    L.append("Code version: " + "; ".join(
        f"git {c['git_head']}, jaxrot sources sha256 {c['jaxrot_sources_sha256']}"
        + (f", uncommitted jaxrot changes: {', '.join(c['jaxrot_uncommitted'])}" if c["jaxrot_uncommitted"]
           else ", jaxrot/ clean")
        for c in map(json.loads, sorted(codes)))
        + (" (**several versions**: jaxrot changed during the run; see code per configuration in suite.json)"
           if len(codes) > 1 else " (the same for every child process)") + ".")
    L += ["", "Parameters (both codes): d = 1, m = 1, k_n = 1e5, gamma_n = gamma_t = 5 force/velocity "
          "(LAMMPS gamman = gammat = 10 = gamma/m_eff), mu = 0.5, Kt = 0, no limit_damping "
          f"(jaxrot clamp_normal=False), dt = t_c/50 = {DT:.6g}, skin 0.1, neighbour check every step "
          "(rebuild at skin/2). jaxrot Scene options pinned: " + ", ".join(f"{k}={v!r}" for k, v in SCENE_OPTIONS.items())
          + " (LAMMPS' velocity Verlet and gran/hooke). LAMMPS 2 threads: `-sf omp -pk omp 2`, OMP_WAIT_POLICY=PASSIVE; jaxrot: XLA CPU on "
          "the same 2 cores.", ""]
    for k in SCENES:
        L.append(f"- {k}: {DESCRIPTION[k]}" + ("" if k in LAMMPS_SCENES else
                 " — jaxrot only (" + ("the LAMMPS peer has no walls" if k == "S3" else "no gradient in LAMMPS") + ")"))
    L.append("")

    # agreement
    if data.get("agreement"):
        L += ["## Physical agreement before timing (float64, same initial state, LAMMPS 1 thread)", "",
              "| scene | N | steps | pair kernel | contacts/sphere jaxrot | LAMMPS | E_kin rel. diff | E_rot rel. diff | max abs dx | max abs dv "
              "| max abs d omega | E_kin start → end | jaxrot sha |", "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---|---|"]
        for a in data["agreement"]:
            L.append(f"| {a['scene']} | {a['n']:,} | {a['n_steps']} | {a.get('pair_kernel', 'jax')} | "
                     f"{a['contacts_per_sphere']['jaxrot']:.4f} | "
                     f"{a['contacts_per_sphere']['lammps']:.4f} | {a['rel_diff_kinetic']:.2e} | "
                     f"{a['rel_diff_rotational']:.2e} | {a['max_abs_dx']:.2e} | {a['max_abs_dv']:.2e} "
                     f"(max v {a['max_abs_v']:.2g}) | {a['max_abs_domega']:.2e} (max w {a['max_abs_omega']:.2g}) | "
                     f"{a['kinetic_energy']['start']:.6g} → {a['kinetic_energy']['lammps']:.6g} | "
                     f"{a['code']['jaxrot_sources_sha256']} |")
        L += ["", "Relative differences |jaxrot - LAMMPS| / |LAMMPS| of the total kinetic (sum 1/2 m v^2) and rotational "
              "(sum 1/5 m R^2 omega^2) energy after the steps; dx by minimum image. The gas (S2) has almost no contact "
              "in 100 steps, so it is also compared after 2000 steps.", ""]

    # targets
    L += ["## Targets (issue 5)", "", "| target | measured | met? |", "|---|---|---|"]
    kernels = [k for k in ("jax", "cpu") if any(jaxrot_config(k, "float32") in r["configs"] for r in results)]
    for kernel in kernels:
        config = jaxrot_config(kernel, "float32")
        who = f"jaxrot float32 (pair_kernel='{kernel}'{', the CPU default' if kernel == 'cpu' else ''})"
        for scene in ("S1", "S2"):
            r = next((r for r in results if r["scene"] == scene and r["size"] == "32k"), None)
            key = f"{config}/lammps-2t"
            if r and key in r["speed_ratios"]:
                q = r["speed_ratios"][key]
                L.append(f"| {scene} 32k: {who} speed >= LAMMPS 2 threads | speed ratio {q['median']:.3f} "
                         f"[{q['min']:.3f}–{q['max']:.3f}] | {'met' if q['median'] >= 1 else 'not met'} |")
            else:
                L.append(f"| {scene} 32k: {who} speed >= LAMMPS 2 threads | not run | — |")
    ex = data.get("exponents", {})
    for kernel in kernels:
        for scene in ("S1", "S2"):
            e = ex.get(f"{scene} {jaxrot_config(kernel, 'float32')}")
            what = f"{scene}, pair_kernel='{kernel}': time/step ∝ N^b, b <= 1.05 (4k to 108k)"
            if e:
                top = max(e["n"])
                L.append(f"| {what} | b = {e['exponent']:.3f} (N = {', '.join(f'{k:,}' for k in e['n'])}) | "
                         f"{'met' if e['exponent'] <= 1.05 else 'not met'}"
                         + ("" if top >= 100000 else " (108k not run)") + " |")
            else:
                L.append(f"| {what} | fewer than 2 sizes >= 4k run | — |")
    L += ["", "Speed ratio = (jaxrot particle-steps/s) / (LAMMPS particle-steps/s) = t_LAMMPS / t_jaxrot within "
          "one round; median over rounds [min–max]. > 1 means jaxrot is faster.", ""]

    # main table
    L += ["## Throughput", "",
          "| scene | N | steps/rep | code | dtype | M particle-steps/s median [min–max] | ms/step | speed ratio vs "
          "LAMMPS 1t | vs LAMMPS 2t | compile+1st run s | contacts/sphere end | peak RSS MiB | bytes/sphere (RSS; state) "
          "| jaxrot sha |",
          "|---|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in results:
        for c, cr in r["configs"].items():
            code, dt = (c.split("-", 1) + [""])[:2]
            if code == "lammps":
                dtype, cname = "float64", (f"LAMMPS {dt[:-1]} thread" + ("s" if dt != "1t" else "")
                                           + f" (cpu/wall {cr.get('cores_used', float('nan')):.2f})")
            else:
                dtype, cname = dt, "jaxrot" + (f" (pair_kernel='{cr['pair_kernel']}')" if cr.get("pair_kernel", "jax") != "jax" else "")
            r1 = r["speed_ratios"].get(f"{c}/lammps-1t")
            r2 = r["speed_ratios"].get(f"{c}/lammps-2t")
            fmt = lambda q: f"{q['median']:.3f} [{q['min']:.2f}–{q['max']:.2f}]" if q else "—"
            comp = cr.get("setup", {}).get("compile_plus_first_run_s")
            cps = cr.get("contacts_per_sphere_end")
            bps = cr.get("bytes_per_sphere")
            sbs = cr.get("setup", {}).get("state_bytes_per_sphere", float("nan"))
            sha = cr["code"]["jaxrot_sources_sha256"] if "code" in cr else "—"
            L.append(
                f"| {r['scene']} | {r['n']:,} | {r['n_steps_per_rep']} | {cname} | {dtype} | "
                f"{cr['particle_steps_per_s'] / 1e6:.3f} [{cr['particle_steps_per_s_min'] / 1e6:.3f}–"
                f"{cr['particle_steps_per_s_max'] / 1e6:.3f}] | {1e3 * cr['median_s_per_step']:.3f} | {fmt(r1)} | "
                f"{fmt(r2)} | {f'{comp:.1f}' if comp is not None else '—'} | "
                f"{f'{cps:.3f}' if cps is not None else '—'} | {cr['peak_rss_kib'] / 1024:.0f} | "
                f"{f'{bps:.0f}; {sbs:.0f}' if bps is not None else '—'} | {sha} |")
    L += ["", "M particle-steps/s = N x steps / wall time of the timed steps / 1e6; [min–max] over the repetitions. "
          "compile+1st run: the first `jaxrot.run` of the worker (LAMMPS has no compile; its setup is outside the "
          "timing). Contacts/sphere at the end of a timed repetition (same initial state and step count in both "
          "codes). Peak RSS: max RSS of the child process (jaxrot: the whole worker, compilation included; LAMMPS: "
          "the LAMMPS process, the largest over the repetitions). cpu/wall: median over repetitions of the LAMMPS "
          "process CPU time (all threads) / wall time, i.e. the cores it really got on the shared machine. bytes/sphere (jaxrot) = (peak RSS - RSS after "
          "importing jax and jaxrot) / N, dominated by XLA's compiler at small N (see the marginal bytes per sphere "
          "below); state = bytes of all arrays of the initial jaxrot State / N.", ""]

    # S4
    s4 = [r for r in results if r["scene"] == "S4"]
    if s4:
        L += ["## S4: gradient of a rollout vs the forward rollout", "",
              "| N | steps | dtype | forward ms | grad ms | grad/forward median [min–max] | grad compile+1st s | "
              "peak RSS MiB | bytes/sphere |", "|---:|---:|---|---:|---:|---:|---:|---:|---:|"]
        for r in s4:
            for c, cr in r["configs"].items():
                g = cr["grad_over_forward"]
                L.append(f"| {r['n']:,} | {r['n_steps_per_rep']} | {c.split('-')[1]}"
                         + (f", pair_kernel='{cr['pair_kernel']}'" if cr.get("pair_kernel", "jax") != "jax" else "") + " | "
                         f"{1e3 * statistics.median(cr['times_s']):.1f} | {1e3 * cr['grad_median_s']:.1f} | "
                         f"{g['median']:.2f} [{g['min']:.2f}–{g['max']:.2f}] | "
                         f"{cr['setup']['grad_compile_plus_first_run_s']:.1f} | {cr['peak_rss_kib'] / 1024:.0f} | "
                         f"{cr['bytes_per_sphere']:.0f} |")
        L += ["", "grad = `jax.jit(jax.grad(f))` with f(params, state) = kinetic + rotational energy after "
              "`jaxrot.rollout(scene, state, params, n)` (checkpoint=None, float per ContactParams leaf); forward = "
              "`jax.jit(f)`; both timed in the same round.", ""]

    # memory growth
    L += ["## Scaling", "", "| scene, configuration | exponent b of time/step ∝ N^b | sizes |", "|---|---:|---|"]
    for k, e in ex.items():
        L.append(f"| {k} | {e['exponent']:.3f} | {', '.join(f'{m:,}' for m in e['n'])} |")
    if not ex:
        L.append("| (fewer than two sizes >= 4k run) | — | — |")
    L.append("")
    mem = []
    for scene in SCENES:
        rs = sorted((r for r in results if r["scene"] == scene), key=lambda r: r["n"])
        for a, b in zip(rs, rs[1:]):
            for c in a["configs"]:
                if c in b["configs"]:
                    mem.append(f"| {scene} {c} | {a['n']:,} → {b['n']:,} | "
                               f"{1024 * (b['configs'][c]['peak_rss_kib'] - a['configs'][c]['peak_rss_kib']) / (b['n'] - a['n']):.0f} |")
    if mem:
        L += ["Marginal peak memory per sphere (difference of peak RSS between consecutive sizes / difference in N):",
              "", "| scene, configuration | sizes | bytes per added sphere |", "|---|---|---:|"] + mem + [""]
    if data.get("not_run"):
        L += ["## Not run", ""] + [f"- {x}" for x in data["not_run"]] + [""]
    path_md.write_text("\n".join(L))


# ---------------------------------------------------------------- main

def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default=None, help="comma list from 1k,4k,32k,108k (default 1k,4k,32k)")
    ap.add_argument("--scenes", default=None, help="comma list from S1,S2,S3,S4 (default all)")
    ap.add_argument("--reps", type=int, default=None, help="interleaved repetitions (default 5, quick 3)")
    ap.add_argument("--dtypes", default=None, help="jaxrot dtypes (default float32,float64; quick float32)")
    ap.add_argument("--kernels", default="jax,cpu",
                    help="jaxrot pair kernels (Scene(pair_kernel=...)): jax (pure JAX) and/or cpu (compiled); default both")
    ap.add_argument("--quick", action="store_true", help="1k, S1 and S2 (unless --scenes), float32, 3 reps, a tenth of the steps, agreement S1 only: < 2 min")
    ap.add_argument("--no-agreement", action="store_true", help="skip the float64 agreement check")
    ap.add_argument("--out", default=None, help="output folder (default benchmarks/results; quick: $TMPDIR/suite_quick)")
    ap.add_argument("--append", action="store_true",
                    help="add this run's results (and agreement checks) to the existing suite.json in --out "
                         "instead of replacing it; results for the same (scene, size) are replaced")
    ap.add_argument("--rerender", metavar="JSON", default=None,
                    help="only rewrite the .md next to a suite.json (e.g. of a run that was stopped)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--x64", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--lammps-child", nargs=2, help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def main():
    args = parse_args()
    if args.worker:
        return worker_main(args.x64)
    if args.lammps_child:
        return lammps_child_main(*args.lammps_child)
    if args.rerender:
        path = pathlib.Path(args.rerender)
        data = json.loads(path.read_text())
        if "finished" not in data:  # stopped before the end: say so
            data["finished"] = "(stopped before the end; the last result was written " + datetime.datetime.fromtimestamp(
                path.stat().st_mtime).astimezone().isoformat(timespec="seconds") + ")"
            data["not_run"] = [n.replace("pending, run in progress: ", "not reached (the run was stopped): ")
                               for n in data["not_run"]]
            done = {r["size"] for r in data["results"]}
            if not any(n.startswith("sizes") for n in data["not_run"]):
                data["not_run"].insert(0, f"sizes {', '.join(s for s in SIZES if s not in done)} (no scene run)")
            if not any("LAMMPS: the peer" in n for n in data["not_run"]):
                data["not_run"].append(STATIC_NOTE)
        write_report(path.with_suffix(".md"), path, data)
        return
    sizes = (args.sizes or ("1k" if args.quick else "1k,4k,32k")).split(",")
    scenes = (args.scenes or ("S1,S2" if args.quick else ",".join(SCENES))).split(",")
    dtypes = (args.dtypes or ("float32" if args.quick else "float32,float64")).split(",")
    for s in sizes:
        if s not in SIZES:
            raise SystemExit(f"--sizes: {s!r} is not one of {SIZES}")
    for s in scenes:
        if s not in SCENES:
            raise SystemExit(f"--scenes: {s!r} is not one of {SCENES}")
    for d in dtypes:
        if d not in ("float32", "float64"):
            raise SystemExit(f"--dtypes: {d!r}; choose float32 and/or float64")
    kernels = args.kernels.split(",")
    for k in kernels:
        if k not in ("jax", "cpu"):
            raise SystemExit(f"--kernels: {k!r}; choose jax and/or cpu")
    reps = args.reps or (3 if args.quick else 5)
    if args.quick:
        for k in PS_PER_REP:
            PS_PER_REP[k] /= 10
    out = pathlib.Path(args.out) if args.out else (
        pathlib.Path(tempfile.gettempdir()) / "suite_quick" if args.quick else HERE / "results")
    out.mkdir(parents=True, exist_ok=True)
    command = " ".join(["python", "benchmarks/suite.py", *sys.argv[1:]])
    t_start = time.time()
    log = lambda msg: print(f"[{time.time() - t_start:7.1f} s] {msg}", flush=True)
    data = {"command": command, "machine": machine_info(), "load_start": load_average(),
            "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "parameters": {"scene_options": SCENE_OPTIONS, "k_n": K_N, "gamma_n": GAMMA_N, "gamma_t": GAMMA_T, "mu": MU, "radius": RADIUS,
                           "mass": MASS, "dt": DT, "t_c": T_C, "skin": SKIN, "ps_per_rep": PS_PER_REP},
            "agreement": [], "results": [], "code_versions": [], "not_run": []}
    planned = [(sc, sz) for sz in sizes for sc in scenes]
    if args.append and (out / "suite.json").exists():
        old = json.loads((out / "suite.json").read_text())
        keep = [r for r in old["results"] if (r["scene"], r["size"]) not in planned]
        data["earlier_runs"] = old.get("earlier_runs", []) + [
            {k: old.get(k) for k in ("command", "started", "finished", "load_start", "load_end")}]
        for e in data["earlier_runs"]:  # commands as a user types them, no interpreter path
            e["command"] = re.sub(r"^\S*python[0-9.]*(?=\s)", "python", e["command"] or "")
        data["agreement"] = old.get("agreement", [])
        data["code_versions"] = old.get("code_versions", [])
        data["lammps_version"] = old.get("lammps_version")
        data["results"] = keep
        data["not_run"] = [n for n in old.get("not_run", []) if n != STATIC_NOTE and not n.startswith(("sizes", "pending", "not reached"))
                           and not n.endswith("(not requested)")]
        data["appended_to"] = True

    def write(final=False):
        done = {(r["scene"], r["size"]) for r in data["results"]}
        pending = [f"{sc} {sz}" for sc, sz in planned if (sc, sz) not in done]
        notes = list(data["not_run"])
        if pending:
            notes.append(("not reached (the run was stopped): " if final else "pending, run in progress: ")
                         + ", ".join(pending))
        write_report(out / "suite.md", out / "suite.json", dict(data, not_run=notes))
    data["not_run"].append(STATIC_NOTE)
    if not args.no_agreement:
        checks = [("S1", 100)] if args.quick else [("S1", 100), ("S2", 100), ("S2", 2000)]
        for scene, steps, kernel in [(sc, st, k) for sc, st in checks for k in kernels]:
            log(f"agreement check {scene} 1k float64, {steps} steps, pair_kernel={kernel!r} ...")
            a = agreement(scene, "1k", steps, kernel)
            data["agreement"].append(a)
            data["code_versions"].append(a["code"])
            data["lammps_version"] = a["lammps_version"]
            log(f"  contacts {a['contacts_per_sphere']}, rel dE_kin {a['rel_diff_kinetic']:.2e}, "
                f"rel dE_rot {a['rel_diff_rotational']:.2e}, max|dx| {a['max_abs_dx']:.2e}")
    for size in sizes:
        for scene in scenes:
            log(f"{scene} {size} ...")
            r = bench(scene, size, reps, dtypes, log, kernels)
            data["results"].append(r)
            for c in r["configs"].values():
                if "code" in c:
                    data["code_versions"].append(c["code"])
                if "lammps_version" in c:
                    data["lammps_version"] = c["lammps_version"]
            data["exponents"] = exponents(data["results"])
            data["load_end"] = load_average()
            write()
    data["not_run"].remove(STATIC_NOTE)  # re-added last
    skipped = [s for s in SIZES if s not in sizes and s not in {r["size"] for r in data["results"]}]
    if skipped:
        data["not_run"].append(f"sizes {', '.join(skipped)} (not requested)")
    missing = [f"{sc} {sz}" for sz in SIZES for sc in SCENES
               if sz in {r["size"] for r in data["results"]}
               and (sc, sz) not in {(r["scene"], r["size"]) for r in data["results"]}]
    if missing:
        data["not_run"].append(f"{', '.join(missing)} (not requested)")
    data["not_run"].append(STATIC_NOTE)
    data["exponents"] = exponents(data["results"])
    data["load_end"] = load_average()
    data["finished"] = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    write(final=True)
    log(f"wrote {out / 'suite.md'} and {out / 'suite.json'}")
    print((out / "suite.md").read_text())


if __name__ == "__main__":
    main()
