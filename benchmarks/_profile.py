"""Where a compiled program's time goes, by the named scopes (``jax.named_scope``) of its
operations: a ``jax.profiler`` trace of repeated calls, each XLA operation attributed
through the ``op_name`` of the optimised HLO to the innermost of the given scopes on its
path (or ``"other"``). Used by ``swarm_profile.py`` and ``mudflow_profile.py``."""

import collections
import gzip
import json
import pathlib
import re
import statistics
import tempfile

import jax


def scope_of_operations(compiled_text: str, scopes: tuple[str, ...]) -> dict[str, str]:
    """HLO instruction name -> the innermost of ``scopes`` in its ``op_name`` (or ``"other"``)."""
    scope_of = {}
    for line in compiled_text.splitlines():
        match = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*?op_name=\"([^\"]+)\"", line)
        if match:
            path = match.group(2).split("/")
            inner = [part for part in path if part in scopes]
            scope_of.setdefault(match.group(1), inner[-1] if inner else "other")
    return scope_of


def _union_length(intervals) -> float:
    total, end = 0.0, -float("inf")
    for start, stop in sorted(intervals):
        if stop > end:
            total += stop - max(start, end)
            end = stop
    return total


def _split_of_one_call(events, scope_of, scopes) -> dict:
    """Busy and own thread time [s] per scope of the XLA operations in ``events``."""
    busy, own = collections.defaultdict(list), collections.Counter()
    by_thread = collections.defaultdict(list)
    for event in events:
        by_thread[event["tid"]].append(event)
    for thread_events in by_thread.values():
        thread_events.sort(key=lambda e: (e["ts"], -e["dur"]))
        stack = []
        for event in thread_events:
            while stack and stack[-1]["ts"] + stack[-1]["dur"] <= event["ts"]:
                stack.pop()
            if stack:  # a while or conditional thunk: its body's time is not its own
                own[scope_of[stack[-1]["name"]]] -= event["dur"]
            own[scope_of[event["name"]]] += event["dur"]
            busy[scope_of[event["name"]]].append((event["ts"], event["ts"] + event["dur"]))
            stack.append(event)
    return {s: {"busy_s": 1e-6 * _union_length(busy[s]), "thread_s": 1e-6 * own[s]} for s in (*scopes, "other")}


def split_by_scope(call, scope_of: dict[str, str], scopes: tuple[str, ...], repeats: int) -> dict:
    """Median busy and own thread time [s] per scope over ``repeats`` calls of ``call``
    (which blocks until its result is ready), each traced on its own: the program runs
    asynchronously after its Python call returns, so a trace holds one call and nothing
    else, rather than a window cut out of a longer trace."""
    splits = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as folder:
            jax.profiler.start_trace(folder, create_perfetto_trace=True)
            call()
            jax.profiler.stop_trace()
            trace = next(pathlib.Path(folder).rglob("*.trace.json.gz"))
            events = [e for e in json.load(gzip.open(trace))["traceEvents"] if e.get("ph") == "X" and "dur" in e]
        splits.append(_split_of_one_call([e for e in events if e["name"] in scope_of], scope_of, scopes))
    median = {
        scope: {key: statistics.median(split[scope][key] for split in splits) for key in ("busy_s", "thread_s")}
        for scope in splits[0]
    }
    return {"traced_calls": len(splits), "scopes": median}
