"""Numerical kernels: pure array functions, jitted and vmapped; no I/O, no raising."""
