"""jaxlip: a differentiable FEMLIP solver in JAX.

Importing the package switches JAX to float64: the solvers, tolerances and gradient
tests assume double precision, so users never have to set ``jax_enable_x64`` themselves.
On Linux with glibc it also lets the C allocator keep freed memory (``jaxlip._allocator``:
compiled programs otherwise page-fault their temporaries in afresh on every call;
``JAXLIP_MALLOC_TOP_PAD=0`` turns this off).
"""

import jax

from . import _allocator

jax.config.update("jax_enable_x64", True)
_allocator.keep_freed_memory(_allocator.top_pad_from_environment())

__version__ = "0.1.0"
