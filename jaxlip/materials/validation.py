"""Range checks that parameter modules run on themselves when built.

A check runs only on concrete numbers (Python, NumPy or concrete JAX arrays). Inside
``jax.grad``, ``jax.vmap`` or ``jax.jit`` the values are tracers and the check is skipped,
so differentiating with respect to a parameter never trips it.
"""

import jax
import numpy as np


def check_range(
    name: str,
    value,
    low: float = -np.inf,
    high: float = np.inf,
    *,
    low_inclusive: bool = False,
    high_inclusive: bool = False,
) -> None:
    """Raise ``ValueError`` naming ``name`` unless every entry of ``value`` lies in the range.

    The range is open at both ends unless ``low_inclusive`` / ``high_inclusive``; NaN
    always fails. ``value`` may be a scalar or an array (a batch of parameter sets).
    """
    if isinstance(value, jax.core.Tracer):
        return
    array = np.asarray(value, dtype=float)
    above = array >= low if low_inclusive else array > low
    below = array <= high if high_inclusive else array < high
    if not np.all(above & below):
        left = "[" if low_inclusive else "("
        right = "]" if high_inclusive else ")"
        raise ValueError(
            f"{name} = {value!r} is outside the allowed range {left}{low}, {high}{right}"
        )
