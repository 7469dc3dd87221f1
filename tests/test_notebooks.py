"""The notebooks run top to bottom (executed with nbclient; the committed files carry no outputs).

Each notebook ends with plain `assert`s on its numbers, so a notebook whose results rot fails
here; its metadata declares how many figures it draws ("jaxrot": {"figures": n}).
"""

import os
import pathlib
import time

import nbformat
import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


# speed_vs_error times the schemes (a benchmark, not a check): with the slow checks. The others run in CI:
# gradient_horizon (the reverse-mode, finite-difference and windowed runs of three scenes, 36 s), rotating_drum (four
# drums, 33500 steps, 46 s), hopper (a silo of 2000 through three orifices, 3 x 10000 steps, 62 s), lifted_cylinder
# (a tube lifted off four beds of 600, 26000 steps, 69-77 s) and plane_shear (four cells of 490 sheared between
# walls of their own material, 24000 steps, 76-85 s), the scenes' laws compiled, the walls' contacts and species
# tables too (timed on the 2-core machine, one notebook at a time, 2026-12-25; gradient_horizon on one core, in
# pytest)
SLOW_NOTEBOOKS = {"speed_vs_error.ipynb"}


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.name in SLOW_NOTEBOOKS else p
                                  for p in NOTEBOOKS], ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path):
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    assert all(c.get("outputs", []) == [] and c.get("execution_count") is None
               for c in nb.cells if c.cell_type == "code"), f"{path.name}: strip the outputs before committing"
    figures = nb.metadata.get("jaxrot", {}).get("figures")
    assert isinstance(figures, int) and figures >= 1, \
        f"{path.name}: declare the number of figures it draws in its metadata, \"jaxrot\": {{\"figures\": n}} (n >= 1)"
    t0 = time.perf_counter()
    # a generous per-cell limit: the machine running CI is shared; each runs in under 60 s when it is not busy
    # (a slow notebook whose run is one cell declares its own: "jaxrot": {"cell_timeout": seconds})
    timeout = nb.metadata.get("jaxrot", {}).get("cell_timeout", 180)
    # the kernel runs with the XLA flags the run was given, not the tests' (tests/conftest.py): as users run it
    env = {**os.environ, "XLA_FLAGS": os.environ["JAXROT_NOTEBOOK_XLA_FLAGS"]}
    NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute(
        env=env)
    elapsed = time.perf_counter() - t0
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) == figures, f"{path.name}: drew {len(images)} figures, its metadata declares {figures}"
    print(f"{path.name}: {elapsed:.1f} s")


def test_the_notebooks_are_there():
    assert {"quickstart.ipynb", "calibration.ipynb", "ensembles.ipynb", "speed_vs_error.ipynb",
            "rotating_drum.ipynb", "hopper.ipynb", "gradient_horizon.ipynb",
            "lifted_cylinder.ipynb", "plane_shear.ipynb"} <= \
        {p.name for p in NOTEBOOKS}
