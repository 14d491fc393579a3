"""Measurements in processes of their own, timed in turn.

Each measurement runs in its own process, so that each has its own peak RSS, and the processes
take their timed runs in rounds: run k of every one before run k + 1 of any, round k starting at
process k (mod their number), so that none always runs right after the same other. A ratio of two
of them then compares runs seconds (not minutes) apart, and a slow spell of a shared machine hits
both sides. All of them are alive together, so the memory is their sum.

The protocol, one line each way: the worker prints ``ready`` after its warm-up; each ``go`` runs
one timed iteration and answers ``[start, seconds]`` (start on CLOCK_MONOTONIC, the same clock in
every process); ``end`` answers the worker's JSON record.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable

#: a run shorter than this (s) is preceded by an untimed one: after the other processes' runs its
#: caches are cold and the cores may have idled down, which costs a 15 ms event-engine run a third
#: of its time but a 250 ms training step almost nothing
REWARM_BELOW_S = 0.5


def serve(timed: Callable[[int], list[float]], warmup: int, finish: Callable[[list[float]], dict],
          stdin=None, stdout=None) -> None:
    """The worker's side: ``timed(n)`` runs n iterations and returns their seconds; ``finish``
    turns the timed runs' seconds into the record."""
    stdin, stdout = stdin or sys.stdin, stdout or sys.stdout
    warm = timed(warmup)  # side by side with the other workers' warm-ups: untimed
    last = warm[-1] if warm else 0.0  # none: the first round re-warms
    print("ready", file=stdout, flush=True)
    times = []
    for line in stdin:
        if line.strip() == "end":
            break
        if last < REWARM_BELOW_S:
            timed(1)
        start = time.monotonic()
        (last,) = timed(1)
        times.append(last)
        print(json.dumps([start, last]), file=stdout, flush=True)
    print(json.dumps(finish(times)), file=stdout, flush=True)


def run(workers: list[tuple[list[str], dict, object]], repeats: int) -> list[dict]:
    """The records of ``workers`` (python arguments, extra environment, a label for errors), each
    with the starts of its timed runs (``run_starts``, monotonic s), in the order given."""
    procs = []
    try:
        for args, env, label in workers:
            err = tempfile.TemporaryFile("w+", errors="replace")
            try:
                proc = subprocess.Popen([sys.executable, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        stderr=err, text=True, env={**os.environ, **env})
            except BaseException:
                err.close()
                raise
            procs.append((proc, err, label))
        starts: list[list[float]] = [[] for _ in procs]
        for proc, err, label in procs:  # they set up and warm up side by side, untimed
            _expect(proc, err, label, "ready")
        for k in range(repeats):
            for i in [(k + j) % len(procs) for j in range(len(procs))]:  # each round starts one further on
                proc, err, label = procs[i]
                _send(proc, err, label, "go")
                start, _ = _expect(proc, err, label, parse=True)
                starts[i].append(start)
        records = []
        for i, (proc, err, label) in enumerate(procs):
            _send(proc, err, label, "end")
            records.append({**_expect(proc, err, label, parse=True), "run_starts": starts[i]})
            proc.wait(timeout=60)
        return records
    finally:
        for proc, err, _ in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            err.close()


def _fail(proc, err, label, why: str):
    proc.kill()
    proc.wait()
    err.seek(0)
    raise RuntimeError(f"bench worker {label} failed ({why}; exit {proc.returncode}):\n{err.read()[-4000:]}")


def _send(proc, err, label, word: str) -> None:
    try:
        proc.stdin.write(word + "\n")
        proc.stdin.flush()
    except OSError:  # it died: a broken pipe
        _fail(proc, err, label, f"it was gone when told {word!r}")


def _expect(proc, err, label, want: str | None = None, parse: bool = False):
    """The worker's next line (``want`` exactly, or JSON when ``parse``)."""
    line = proc.stdout.readline()
    if not line:
        _fail(proc, err, label, "it ended without answering")
    if want is not None and line.strip() != want:
        _fail(proc, err, label, f"it said {line.strip()[:200]!r}, not {want!r}")
    if parse:
        try:
            return json.loads(line)
        except ValueError:
            _fail(proc, err, label, f"it said {line.strip()[:200]!r}, not a JSON line")
    return line
