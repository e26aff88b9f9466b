"""Quadratic programs: the backend-neutral result, the sparse MPC layout, the OSQP backend, exact refinement."""
