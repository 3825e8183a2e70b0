"""The public API: every name the packages export resolves, ``import jaxlip`` stays light
(no matplotlib) and every module imports."""

import importlib
import pathlib
import subprocess
import sys

import pytest

import jaxlip

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("package", ["jaxlip", "jaxlip.femlip", "jaxlip.mudflow", "jaxlip.stokes", "jaxlip.swarm"])
def test_every_exported_name_resolves(package):
    module = importlib.import_module(package)
    assert len(set(module.__all__)) == len(module.__all__)
    missing = [name for name in module.__all__ if not hasattr(module, name)]
    assert not missing, f"{package}.__all__ names what it does not define: {missing}"


def test_the_top_level_api_is_the_one_users_reach_for():
    assert jaxlip.mudflow.__name__ == "jaxlip.mudflow"  # the subpackage, not its builder function
    assert jaxlip.simulate is jaxlip.mudflow.gradients.simulate
    assert jaxlip.run_mudflow is jaxlip.mudflow.run.run_mudflow
    assert jaxlip.Swarm is jaxlip.swarm.swarm.Swarm


def _fresh_python(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_import_jaxlip_does_not_import_matplotlib():
    # A fresh interpreter: this one may have imported matplotlib for other tests.
    out = _fresh_python(
        "import sys, jaxlip\n"
        "print(sorted(m for m in sys.modules if m == 'matplotlib' or m.startswith('matplotlib.')))\n"
    )
    assert out.strip() == "[]", f"import jaxlip imported {out.strip()}"


def test_the_figure_modules_leave_the_users_backend_alone():
    # A notebook's inline backend must survive a run that writes its figures.
    out = _fresh_python(
        "import matplotlib\n"
        "matplotlib.use('svg')\n"
        "import jaxlip.plot, jaxlip.mudflow.figures\n"
        "fig, ax = jaxlip.plot.subplots(1, 2)\n"
        "print(matplotlib.get_backend(), type(fig.canvas).__name__, len(ax))\n"
    )
    assert out.split() == ["svg", "FigureCanvasAgg", "2"]


def test_every_module_imports():
    """Every module of the package imports in a fresh interpreter, after the package itself
    (which every import of a module runs first, so an import cycle fails ``import jaxlip``)."""
    out = _fresh_python(
        "import importlib, pkgutil\n"
        "import jaxlip\n"
        "names = sorted(m.name for m in pkgutil.walk_packages(jaxlip.__path__, 'jaxlip.'))\n"
        "failed = []\n"
        "for name in names:\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except Exception as error:\n"
        "        failed.append(f'{name}: {type(error).__name__}: {error}')\n"
        "print(len(names))\n"
        "print('\\n'.join(failed))\n"
    )
    count, *failed = out.strip().split("\n")
    assert int(count) > 40
    assert not [line for line in failed if line], "\n".join(failed)
