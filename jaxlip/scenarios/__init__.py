"""Builders for the generic named cases: analytic Stokes benchmarks (SolCx, SolKz), the
mudflow's Stokes system as an elastic block in air, and the Rayleigh-Taylor instability
(the seed mudflow is ``jaxlip.mudflow``)."""
