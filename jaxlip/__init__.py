"""jaxlip: a differentiable FEMLIP solver in JAX.

Importing the package switches JAX to float64: the solvers, tolerances and gradient
tests assume double precision, so users never have to set ``jax_enable_x64`` themselves.
"""

import jax

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"
