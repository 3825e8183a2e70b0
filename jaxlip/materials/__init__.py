"""Constitutive laws as pure functions of (increment, old state, parameters, dt)."""
