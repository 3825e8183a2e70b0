"""What JAX traces while a block of code runs, read off ``jax.monitoring``'s trace event.

A jitted function that hits its in-memory cache is neither traced nor compiled again, so a
count of zero for a function already called in the process shows that it was reused; unlike
``equinox.debug.assert_max_traces`` this needs no new wrapper, which would compile anew."""

import collections
import contextlib
from collections.abc import Iterator

import jax.monitoring

TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"


@contextlib.contextmanager
def traces() -> Iterator[collections.Counter]:
    """A counter of the jit traces inside the block, by function name."""
    counts: collections.Counter = collections.Counter()

    def listener(event: str, duration: float, fun_name: str | None = None, **_) -> None:
        if event == TRACE_EVENT:
            counts[fun_name] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counts
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
