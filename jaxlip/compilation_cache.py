"""JAX's persistent compilation cache for the ``jaxlip`` command and the studies.

Compiling a run's chunk takes most of a small run (tens of seconds to minutes on two
cores, ``docs/performance.md``); the cache keeps the compiled programs on disk, so a
second run with the same mesh and static options loads them instead. A program is
stored only if it holds no host callback (the mudflow's chunk holds none: its checks are
returned as flags and read on the host) and took at least
``jax_persistent_cache_min_compile_time_secs`` (JAX's default, 1 s) to compile.

The folder is, first found: the ``directory`` given, ``$JAXLIP_COMPILATION_CACHE``,
``$XDG_CACHE_HOME/jaxlip/jax``, ``~/.cache/jaxlip/jax``; ``JAXLIP_COMPILATION_CACHE=none``
turns the cache off where no folder is given (as ``--no-compilation-cache``; the test suite
runs so). Entries are keyed by the program, the JAX version and the machine, so a stale
entry is never used; deleting the folder is always safe.
"""

import logging
import os
from pathlib import Path

import jax

ENVIRONMENT_VARIABLE = "JAXLIP_COMPILATION_CACHE"
OFF = "none"  # the variable's value that turns the cache off


def wanted() -> bool:
    """Whether the environment leaves the cache on (``JAXLIP_COMPILATION_CACHE`` is not ``none``)."""
    return os.environ.get(ENVIRONMENT_VARIABLE, "").strip().lower() != OFF


def default_directory() -> Path:
    """The cache folder when none is given (module docstring)."""
    if os.environ.get(ENVIRONMENT_VARIABLE) and wanted():
        return Path(os.environ[ENVIRONMENT_VARIABLE]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "jaxlip" / "jax"


def enable(directory: str | Path | None = None) -> Path:
    """Keep compiled programs in ``directory`` (default: :func:`default_directory`), created
    if missing; returns it. Programs compiled before the call are not stored."""
    path = Path(directory).expanduser() if directory is not None else default_directory()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ValueError(f"compilation cache: cannot create the folder {str(path)!r} ({error.strerror})") from error
    jax.config.update("jax_compilation_cache_dir", str(path))
    return path


def record_hits() -> list[str]:
    """A list that from now on fills with the name of each program loaded from the cache
    (``jit_advance``, ...), read off JAX's compiler log (its debug message "Persistent
    compilation cache hit for 'NAME'"); for benchmarks and tests of the cache."""
    hits: list[str] = []

    class _Hits(logging.Handler):
        def emit(self, record):
            message = record.getMessage()
            if "cache hit for" in message:
                hits.append(message.split("'")[1])

    logger = logging.getLogger("jax._src.compiler")
    logger.addHandler(_Hits())
    logger.setLevel(logging.DEBUG)
    return hits
