"""The notebooks in notebooks/ run end to end at their small size (``JAXLIP_NOTEBOOK_SMALL=1``).

Each compiles one or more differentiable mudflow runs (1-3 minutes a compilation on a CPU),
so they are ``slow``: ``python -m pytest -m slow tests/test_notebooks.py``. They need
``nbclient``, ``nbformat`` and ``ipykernel`` (the ``test`` extra); without them the tests skip.
The notebooks are committed without outputs, which :func:`test_notebooks_are_committed_clean`
checks (fast, plain JSON).
"""

import json
import os
import pathlib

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
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    notebook = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(notebook, timeout=1800, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    errors = [o for c in notebook.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
