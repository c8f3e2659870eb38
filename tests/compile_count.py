"""Counting XLA compilations in a test (no timing: only how many happen)."""

import contextlib

import jax.monitoring

_EVENT = "/jax/core/compile/backend_compile_duration"


@contextlib.contextmanager
def counting_compiles():
    """Within the block, the returned list gains one entry (its duration, s)
    per XLA compilation this process runs."""
    compiles = []

    def listener(event, duration, **kwargs):
        if event == _EVENT:
            compiles.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield compiles
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
