import os
import pathlib

import jaxlip  # noqa: F401  (switches on float64 before any test builds an array)
import pytest


def pytest_configure(config):
    """The default selection (no slow runs) compiles far more than it runs, and on CPU most
    of XLA's compile time is LLVM optimising the generated code: at level 0 the default
    suite took 7 min 7 s against 10 min 50 s (2-core VM, same results). The slow
    validation runs are run-bound and keep the default level; so does a user's own
    XLA_FLAGS. Set here, before any test module starts XLA's backend."""
    if "not slow" in (config.getoption("markexpr") or ""):
        os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")
    # The commands that tests run in-process compile anew (no persistent compilation cache):
    # a cache switched on in a pytest worker stores every later test's programs, and XLA
    # has crashed a worker serialising one (docs/limitations.md "Tooling").
    os.environ.setdefault("JAXLIP_COMPILATION_CACHE", "none")


def pytest_collection_modifyitems(items):
    """Each test file is one xdist group (``--dist loadgroup``), so a file's tests share
    their compiled programs in one worker, unless the file names a group of its own: the
    mudflow files whose runs compile the same chunk share a worker that way."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.path.name))


SHARED_DATA = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def shared_data() -> pathlib.Path:
    """The project's shared reference data folder (``../shared/data`` beside the repo)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"reference data folder {SHARED_DATA} not found")
    return SHARED_DATA
