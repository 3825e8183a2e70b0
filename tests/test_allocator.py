import os
import platform
import subprocess
import sys

import pytest

from jaxlip import _allocator


@pytest.mark.parametrize("value", ["abc", "-1", str(2**31)])
def test_a_bad_top_pad_is_refused_naming_the_variable(value):
    env = dict(os.environ, JAXLIP_MALLOC_TOP_PAD=value)
    result = subprocess.run([sys.executable, "-c", "import jaxlip"], env=env, capture_output=True, text=True)
    assert result.returncode != 0
    assert f"JAXLIP_MALLOC_TOP_PAD={value!r}" in result.stderr and "[0, 2**31)" in result.stderr


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_glibc_accepts_the_top_pad():
    assert _allocator.keep_freed_memory(_allocator.top_pad_from_environment())
    assert not _allocator.keep_freed_memory(0)
