import os
import pathlib

# The suite compiles far more than it runs, and on CPU most of XLA's compile time is LLVM
# optimising the generated code: at level 0 the default suite took 7 min 7 s against
# 10 min 50 s (2-core VM, same results). Set XLA_FLAGS yourself to test at the default level.
# Before jaxlip: XLA reads the flags when its backend starts.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")

import jaxlip  # noqa: E402, F401  (switches on float64 before any test builds an array)
import pytest

SHARED_DATA = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """The project's shared reference data folder (``../shared/data`` beside the repo)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"reference data folder {SHARED_DATA} not found")
    return SHARED_DATA
