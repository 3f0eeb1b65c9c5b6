"""The example notebooks: committed without outputs, and each runs end to end in QUICK mode.

Each notebook is executed with nbclient (kernel ``python3``) in a temporary working directory,
after ``QUICK = True`` has been appended to its ``parameters`` cell, with matplotlib's
non-interactive Agg backend. Its last cell prints one ``HSJAX_RESULT {json}`` line of key results,
and the tests check physics on it: no overlaps, packing fractions of a random loose packing,
one table row per schedule or system, padding slots that never moved.

Sane ranges (not fitted to a run): a poured random packing of equal hard spheres lies between
random loose packing under gravity and random close packing, and never reaches the crystal's
0.74; a short pour is looser, a mechanically stable one denser than about 0.5. Hence
0.45 < phi < 0.66 for any settled bed here; the hot-start anneals of the quick schedule sweep
(680 passes) can be looser, so their floor is 0.3.
"""

import json
import os
import time

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOK_DIR = os.path.join(ROOT, "notebooks")
NOTEBOOKS = ["01_pour_and_analyse.ipynb", "02_anneal_schedule_sweep.ipynb", "03_size_scan.ipynb"]
CELL_TIMEOUT_S = 600  # generous: a loaded 2-core machine compiles slowly; QUICK itself is < 1 min idle
MARKER = "HSJAX_RESULT "


def _read(name):
    return nbformat.read(os.path.join(NOTEBOOK_DIR, name), as_version=4)


def _parameters_cell(nb):
    cells = [c for c in nb.cells if c.cell_type == "code"]
    assert cells and "parameters" in cells[0].metadata.get("tags", []), "first code cell must be tagged 'parameters'"
    return cells[0]


def _repo_listing():
    """Top-level and notebooks/ entries (a notebook run must not add files to the repository)."""
    return sorted(os.listdir(ROOT)), sorted(os.listdir(NOTEBOOK_DIR))


def _execute(name, tmp_path):
    nb = _read(name)
    params = _parameters_cell(nb)
    params.source += "\nQUICK = True  # injected by tests/test_notebooks.py\n"
    nb.cells.append(nbformat.v4.new_code_cell(
        "import matplotlib, tempfile\nprint('HSJAX_ENV', matplotlib.get_backend(), tempfile.gettempdir())"))
    work = tmp_path / "work"
    work.mkdir()
    (tmp_path / "tmp").mkdir()
    # The kernel's environment: matplotlib's non-interactive Agg backend (no display needed), and
    # temporary files (the schedule sweep's run folder) under tmp_path, which pytest cleans up.
    env = dict(os.environ, MPLBACKEND="Agg", MPLCONFIGDIR=str(tmp_path / "mpl"), TMPDIR=str(tmp_path / "tmp"))
    before = _repo_listing()
    t0 = time.perf_counter()
    client = NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                            resources={"metadata": {"path": str(work)}})
    client.execute(env=env)
    seconds = time.perf_counter() - t0
    assert _repo_listing() == before, "executing the notebook wrote into the repository"
    lines = [line for cell in nb.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
             if out.get("output_type") == "stream" and out.get("name") == "stdout"
             for line in out["text"].splitlines() if line.startswith(MARKER)]
    assert len(lines) == 1, f"expected one {MARKER!r} line, got {len(lines)}"
    errors = [out for cell in nb.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
              if out.get("output_type") == "error"]
    assert not errors
    result = json.loads(lines[0][len(MARKER):])
    backend, tmp = nb.cells[-1].outputs[0]["text"].split()[1:]
    assert backend.lower() == "agg" and tmp == str(tmp_path / "tmp")
    assert result["quick"] is True
    print(f"{name}: executed in {seconds:.1f} s wall (kernel start included); in the kernel "
          f"{result['seconds']:.1f} s wall, {result['cpu_seconds']:.1f} s CPU")
    return result


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_notebook_has_no_outputs(name):
    nb = _read(name)
    nbformat.validate(nb)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, cell.source[:60]
    params = _parameters_cell(nb)
    assert "QUICK = " in params.source
    assert nb.cells[0].cell_type == "markdown"  # each notebook starts by explaining itself


def test_pour_and_analyse(tmp_path):
    r = _execute("01_pour_and_analyse.ipynb", tmp_path)
    assert r["overlaps"] == 0 and r["outside"] == 0
    assert r["min_nn_ratio"] >= 1.0 - 1e-6  # hard spheres: no centre closer than d (float32 slack)
    assert 0.45 < r["bulk_packing_fraction"] < 0.66
    assert 0.45 < r["plane_growth_mean"] < 0.66
    assert 0.45 < r["spherical_growth_corrected"] < 0.66
    # the thesis's method loses the volume of sample spheres poking out of the bed: never denser
    assert 0.3 < r["spherical_growth_thesis"] <= r["spherical_growth_corrected"] + 0.02
    # the bed settled: the mean height fell from the random insertion (about half the box, 2.5 in
    # = 8.3 d) to a bed of about 2.9 in (mean height well under 6 d)
    assert r["energy_last"] < 0.75 * r["energy_first"]
    c = r["coordination"]
    assert c["1.01"] <= c["1.05"] <= c["1.10"]  # counts are nested shells
    assert 3.0 < c["1.05"] < 8.0  # mechanically stable loose packing: between ~4 and isostatic 6 +- 2
    assert 0.95 < r["rdf_peak_r_over_d"] < 1.1  # the contact peak
    assert 1.0 - 1e-6 <= r["median_nn_ratio"] < 1.01  # settled spheres touch (thesis: 1 + 7e-6)
    # disordered: local q6 well below fcc's 0.575, global Q6 far below a crystal's
    assert r["q6_local"] < 0.55 and abs(r["q6_global"]) < 0.3


def test_anneal_schedule_sweep(tmp_path):
    r = _execute("02_anneal_schedule_sweep.ipynb", tmp_path)
    k, replicas = len(r["schedules"]), r["replicas"]
    assert k == 4 and len(r["rows"]) == k  # one row per schedule
    assert all(row["count"] == replicas and len(row["values"]) == replicas for row in r["rows"])
    assert len(r["overlaps"]) == k * replicas and set(r["overlaps"]) == {0} and set(r["outside"]) == {0}
    assert r["final_temperature"] == [0.0] * (k * replicas)  # every member ended in the quench
    # the optax ramps evaluate in float32: 15.81 to float32 precision
    assert r["first_temperature"] == pytest.approx([15.81, 15.81, 15.81, 0.0], rel=1e-6)
    for row in r["rows"]:
        assert all(0.3 < v < 0.66 for v in row["values"]), row
    assert len(r["q6_global"]) == k * replicas


def test_size_scan(tmp_path):
    r = _execute("03_size_scan.ipynb", tmp_path)
    systems, replicas = r["systems"], r["replicas"]
    assert len(r["rows"]) == len(systems) == r["summary_rows"]  # one row per system
    n_max = max(n for n, _ in systems)
    assert r["n_max"] == n_max
    assert r["active_per_member"] == [n for n, _ in systems for _ in range(replicas)]
    padded = sum(n < n_max for n, _ in systems) * replicas
    assert len(r["inactive_unmoved"]) == padded > 0 and all(r["inactive_unmoved"])  # padding never moves
    assert set(r["overlaps"]) == {0} and set(r["outside"]) == {0}
    for row in r["rows"]:
        assert len(row["values"]) == replicas
        assert all(0.45 < v < 0.66 for v in row["values"]), row


def test_the_generator_makes_exactly_the_committed_notebooks():
    """notebooks/make_notebooks.py is where the notebooks are edited: what it builds now is, byte for
    byte, what is committed (regenerate with ``python3 notebooks/make_notebooks.py``)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_notebooks", os.path.join(NOTEBOOK_DIR, "make_notebooks.py"))
    generator = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(generator)
    assert sorted(generator.NOTEBOOKS) == sorted(NOTEBOOKS)
    for name, cells in generator.NOTEBOOKS.items():
        with open(os.path.join(NOTEBOOK_DIR, name), encoding="utf-8") as handle:
            committed = handle.read()
        built = nbformat.writes(generator.build(cells))
        assert built.rstrip("\n") == committed.rstrip("\n"), (
            f"{name} differs from what notebooks/make_notebooks.py builds; run python3 notebooks/make_notebooks.py")
