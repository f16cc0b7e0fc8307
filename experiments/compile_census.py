"""pytest plugin: where the suite's XLA compile time goes, per test, and which compiles could
have been cache hits.

    PYTHONPATH=experiments python -m pytest -q -n 2 -p compile_census
    python experiments/compile_census.py            # the summary of the last census

Each process (the pytest main process and every xdist worker) appends one JSON line per
backend compilation (``/jax/core/compile/backend_compile_duration``: seconds, program name,
the test that was running, setup included) and per persistent-cache hit or miss to
``$TRIPOD_CENSUS_DIR/compiles-<worker>.jsonl`` (default ``runs/census``). With
``TRIPOD_CENSUS_EXPLAIN=1`` it also turns on ``jax_explain_cache_misses`` and keeps JAX's
explanation of every re-trace of a function called from a test whose earlier keys all
differ (``explain-<worker>.txt``): a dtype or weak type that changed between two calls shows
there as "different input types".
"""

from __future__ import annotations

import collections
import json
import logging
import os
import sys
import time
from pathlib import Path

import jax
import jax.monitoring as monitoring

_DIR = Path(os.environ.get("TRIPOD_CENSUS_DIR", "runs/census"))
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "main")
_current = {"test": None}


def _write(name: str, row: dict) -> None:
    _DIR.mkdir(parents=True, exist_ok=True)
    with open(_DIR / f"{name}-{_WORKER}.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")


def _on_duration(event: str, secs: float, **kw) -> None:
    if event.endswith("backend_compile_duration"):
        _write("compiles", {"test": _current["test"], "event": "compile", "s": secs,
                            "fun": kw.get("fun_name"), "t": time.time()})


def _on_event(event: str, **kw) -> None:
    if event.endswith(("cache_hits", "cache_misses")):
        _write("compiles", {"test": _current["test"], "event": event.rsplit("/", 1)[-1],
                            "t": time.time()})


class _Explain(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        first = msg.split("\n", 1)[0]
        if "previously seen" in msg and "/tests/" in first:
            _DIR.mkdir(parents=True, exist_ok=True)
            with open(_DIR / f"explain-{_WORKER}.txt", "a") as f:
                f.write(f"### {_current['test']}\n{msg}\n")


def pytest_configure(config) -> None:
    monitoring.register_event_duration_secs_listener(_on_duration)
    monitoring.register_event_listener(_on_event)
    if os.environ.get("TRIPOD_CENSUS_EXPLAIN") == "1":
        jax.config.update("jax_explain_cache_misses", True)
        log = logging.getLogger("jax._src.interpreters.partial_eval")
        log.addHandler(_Explain())
        log.setLevel(logging.WARNING)


def pytest_runtest_setup(item) -> None:
    _current["test"] = item.nodeid


def summary(directory: Path = _DIR, top: int = 25) -> str:
    """Total compile seconds, by test (largest first) and by size class of program."""
    rows = [json.loads(line) for p in sorted(directory.glob("compiles-*.jsonl"))
            for line in p.read_text().splitlines()]
    comp = [r for r in rows if r["event"] == "compile"]
    by_test = collections.defaultdict(lambda: [0, 0.0])
    for r in comp:
        by_test[r["test"]][0] += 1
        by_test[r["test"]][1] += r["s"]
    out = [f"{sum(r['s'] for r in comp):.1f} s of backend compilation in {len(comp)} programs"]
    for lo, hi in ((0.0, 1.0), (1.0, 5.0), (5.0, 20.0), (20.0, float("inf"))):
        sel = [r["s"] for r in comp if lo <= r["s"] < hi]
        out.append(f"  programs of {lo:g}–{hi:g} s: {len(sel)}, {sum(sel):.1f} s")
    for test, (n, s) in sorted(by_test.items(), key=lambda kv: -kv[1][1])[:top]:
        out.append(f"{s:8.1f} s {n:5d} programs  {test}")
    return "\n".join(out)


if __name__ == "__main__":
    print(summary(Path(sys.argv[1]) if len(sys.argv) > 1 else _DIR))
