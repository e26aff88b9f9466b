"""Steady-state targets: steady states of a model, within its bounds, closest to references."""
