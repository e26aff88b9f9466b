"""Peer implementations of the benchmark controllers, for timing and equality checks.

Each peer solves the same optimal control problem as one of the convexmpc controllers
with another toolchain, and follows the controller protocol (``step(x, x_ref, u_ref)``
returning an object with ``u``, ``X``, ``U``, ``status``, ``iterations``; ``reset()``), so
:func:`convexmpc.simulate` runs it unchanged.
"""
