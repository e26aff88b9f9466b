"""Estimation for offset-free MPC: Kalman filters with disturbance models, steady-state targets, OffsetFreeMPC."""
