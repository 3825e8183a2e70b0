"""Constitutive laws as pure functions of (increment, old state, parameters, dt).

One module per law, all mesh-free, for ONE material point (``jax.vmap`` over particles):

- :mod:`.maxwell` (viscoelastic, Jaumann), :mod:`.plasol` (Van Eekelen elasto-plasticity,
  surface in :mod:`.vaneekelen`; its hardening surface and its Newton return in the private
  :mod:`._plasol_surface` and :mod:`._plasol_return`), :mod:`.bingham` (viscous and elastic-Bingham),
  :mod:`.transition` (SOLID / FAILED / FLUID / REST by the second-order work),
  :mod:`.viscous` (the compressible, memoryless air);
- each has ``update(params, state, strain_increment, dt, rotation=0.0) -> (state, info)``
  with :class:`.state.MaterialState` and :class:`.state.MaterialInfo` (what the solver needs);
- shared helpers: :mod:`.tensors` (Voigt algebra, safe invariants, kinematics),
  :mod:`.elasticity`, :mod:`.tension` (the tension cut-off with gap closure),
  :mod:`.validation`; :mod:`.drive` runs a law along laboratory paths.
"""
