"""The notebooks in notebooks/ run end to end at their small size (``JAXLIP_NOTEBOOK_SMALL=1``).

Each compiles one or more differentiable mudflow runs (1-3 minutes a compilation on a CPU),
so they are ``slow``: ``python -m pytest -m slow tests/test_notebooks.py``. They need
``nbclient``, ``nbformat`` and ``ipykernel`` (the ``test`` extra); without them the tests skip.
The notebooks are committed without outputs, which :func:`test_notebooks_are_committed_clean`
checks (fast, plain JSON). Beyond running without an error, each executed notebook is held to
what it exists to show: its figures, and the numbers it prints or writes (:data:`CHECKS`).
"""

import csv
import json
import os
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def test_notebooks_are_committed_clean():
    assert [p.name for p in NOTEBOOKS] == ["01_mudflow.ipynb", "02_sensitivity.ipynb", "03_calibration.ipynb"]
    for path in NOTEBOOKS:
        document = json.loads(path.read_text())
        assert (document["nbformat"], document["nbformat_minor"]) >= (4, 5)
        ids = [c.get("id") for c in document["cells"]]
        assert None not in ids and len(set(ids)) == len(ids), f"{path.name}: nbformat 4.5 wants a unique id per cell"
        code = [c for c in document["cells"] if c["cell_type"] == "code"]
        assert code, path.name
        for cell in code:
            assert cell["outputs"] == [] and cell["execution_count"] is None, f"{path.name}: commit without outputs"
        assert "JAXLIP_NOTEBOOK_SMALL" in "".join("".join(c["source"]) for c in code), path.name


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_small(path, tmp_path, monkeypatch):
    nbclient = pytest.importorskip("nbclient", reason="nbclient is not installed (pip install -e '.[test]')")
    nbformat = pytest.importorskip("nbformat", reason="nbformat is not installed (pip install -e '.[test]')")
    pytest.importorskip("ipykernel", reason="ipykernel is not installed: no Python kernel to run the notebooks")
    monkeypatch.setenv("JAXLIP_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("JAXLIP_NOTEBOOK_OUT", str(tmp_path))
    # No MPLBACKEND: the kernel's inline backend turns every plt.show() into an image output,
    # which the checks count.
    monkeypatch.delenv("MPLBACKEND", raising=False)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    notebook = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(notebook, timeout=1800, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    outputs = [o for c in notebook.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    errors = [o for o in outputs if o.get("output_type") == "error"]
    assert not errors
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    minimum_images, check = CHECKS[path.stem]
    assert len(images) >= minimum_images, f"{path.name}: {len(images)} figures shown, expected {minimum_images}"
    check(text, tmp_path)


def _check_mudflow(text: str, out: pathlib.Path):
    """01: the run's files hold the run: a time series whose last force pushes the obstacle
    down the slope, and the states picture as a PNG."""
    run = out / "01_mudflow_small"
    with open(run / "timeseries.csv") as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    steps = int(re.search(r"^(\d+) steps in", text, re.M).group(1))
    assert len(rows) == steps
    assert float(rows[-1]["force_x"]) > 0.0
    assert (run / "states.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _check_sensitivity(text: str, out: pathlib.Path):
    """02: reverse mode against central differences, printed per parameter, and forward mode
    (the last entry of each jvp series) against reverse mode."""
    differences = dict(re.findall(r"dF/d(\w+)\s*: reverse mode .*relative difference (\S+)", text))
    assert set(differences) == {"eta", "so", "cf"}, text
    # Measured 1.09e-4 for eta (2026-12-20): under inertia the whole-run gradients miss central
    # differences at the 1e-4 level (docs/limitations.md, "Gradients"); a wrong derivative is
    # off by far more.
    for name, difference in differences.items():
        assert float(difference) < 5e-4, f"d F / d {name}: reverse mode vs central differences {difference}"
    modes = re.findall(r"^(\w+): jvp\s+(\S+), grad\s+(\S+)", text, re.M)
    assert len(modes) == 3, text
    for name, forward, reverse in modes:
        assert abs(float(forward) - float(reverse)) <= 1e-8 * max(abs(float(reverse)), 1e-30), name


def _check_calibration(text: str, out: pathlib.Path):
    """03: the report written and its fit no worse than its start."""
    report = json.loads((out / "03_calibration_small" / "calibration.json").read_text())
    assert set(report["fit"]) == {"eta", "so"}
    assert report["loss_final"] <= report["loss_start"]
    assert (out / "03_calibration_small" / "calibration.png").stat().st_size > 0


# Figures each notebook shows at least, and the check of what it computed.
CHECKS = {
    "01_mudflow": (5, _check_mudflow),
    "02_sensitivity": (2, _check_sensitivity),
    "03_calibration": (2, _check_calibration),
}
