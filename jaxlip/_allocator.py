"""The C allocator's handling of freed memory (glibc on Linux).

XLA's CPU runtime allocates a compiled program's temporaries with ``malloc`` on every
call and frees them at its end. glibc gives freed memory at the top of its heap back to
the operating system (beyond 128 KiB), so the next call page-faults the same tens to
hundreds of MiB in afresh. On the particle weights of a 72 x 48 x 36 swarm those page
faults took most of the call, and a large share of a whole Rayleigh-Taylor step
(docs/performance.md, "Particle work against the solve").

``keep_freed_memory`` raises glibc's ``M_TOP_PAD``: the heap keeps up to that much freed
memory mapped instead of returning it, at the price of a resident size that stays near
its peak. ``import jaxlip`` applies it with 1 GiB unless the environment variable
``JAXLIP_MALLOC_TOP_PAD`` says otherwise (bytes; ``0`` leaves glibc's default).
"""

import ctypes
import os
import platform

ENVIRONMENT_VARIABLE = "JAXLIP_MALLOC_TOP_PAD"
DEFAULT_TOP_PAD = 1 << 30  # [bytes]
_M_TOP_PAD = -2  # glibc's malloc.h


def top_pad_from_environment() -> int:
    """The pad in bytes that ``JAXLIP_MALLOC_TOP_PAD`` asks for (default 1 GiB)."""
    value = os.environ.get(ENVIRONMENT_VARIABLE, str(DEFAULT_TOP_PAD))
    try:
        pad = int(value)
    except ValueError:
        pad = -1
    if not 0 <= pad < 2**31:  # mallopt takes a C int
        raise ValueError(f"{ENVIRONMENT_VARIABLE}={value!r} must be a whole number of bytes in [0, 2**31)")
    return pad


def keep_freed_memory(pad: int) -> bool:
    """Let glibc keep up to ``pad`` bytes of freed heap memory mapped. Returns whether the
    setting was applied (False on other C libraries, or when ``pad`` is 0)."""
    if pad == 0 or platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    # The process's own symbols include libc's (ctypes.util.find_library would run a
    # subprocess at every import).
    return bool(ctypes.CDLL(None).mallopt(_M_TOP_PAD, ctypes.c_int(pad)))
