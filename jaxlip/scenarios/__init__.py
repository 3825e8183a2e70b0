"""Builders for named cases (analytic benchmarks and the seed mudflow)."""
