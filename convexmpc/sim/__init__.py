"""Closed-loop simulation, reference schedules and tracking metrics."""
