"""The device's idle fraction during Phi-Nav's collection (issue 5: "no idle device"), read from a
`jax.profiler.trace(..., create_perfetto_trace=True)` capture: pure functions over its loaded
Chrome/perfetto JSON events (`load_trace`).

Within a window (the span of one annotation, e.g. `phinav/collect` around `Trainer.collect`), the
device is busy where any of its compute events runs: busy = the length of the union of those
intervals (overlapping and nested events merged), idle fraction = 1 - busy / wall. Which tracks
are the device (`device_tracks`):
  - an accelerator (a process named `/device:GPU:N`, `/device:TPU:N`): the complete events of its
    `Stream #...` threads (kernels and copies as the GPU ran them); where a device process has
    no stream thread, its events that name an XLA op (`args.hlo_op`);
  - the CPU (no device process): XLA's CPU ops run on host threads (`tf_XLAPjRtCpuClient/...`,
    sometimes the calling thread), so the "device" is the events that name an XLA op
    (`args.hlo_op`) on whichever host thread ran them; the Eigen worker threads they fan out to
    carry only instant markers and are not counted.
Times are in the trace's microseconds. `load_events` reads a capture's `.xplane.pb` (every
event) in preference to its perfetto JSON, which keeps only about the first million events.
"""

from __future__ import annotations

import gzip
import json
import re
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path

TRACE_FILE = "perfetto_trace.json.gz"
XPLANE = "*.xplane.pb"
ACCELERATOR_PREFIXES = ("/device:GPU", "/device:TPU")


def find_trace(log_dir: str | Path, pattern: str = TRACE_FILE) -> Path:
    """The newest `plugins/profile/<run>/<pattern>` under a trace's log dir (the perfetto JSON,
    or `XPLANE` for the profiler's own record)."""
    found = sorted(Path(log_dir).glob(f"plugins/profile/*/{pattern}"))
    if not found:
        raise FileNotFoundError(f"{log_dir}: no plugins/profile/*/{pattern} (was a trace "
                                "captured there, with create_perfetto_trace=True for the JSON?)")
    return found[-1]


def load_xplane(path: str | Path) -> list[dict]:
    """The events of a profiler's `.xplane.pb` in the perfetto JSON's form: a process per plane,
    a thread per line (their names as metadata events), a complete event per event with a
    duration, its `hlo_op`/`hlo_module` stats as args. The perfetto JSON stops at about a
    million events (a longer capture loses its end); this record holds them all."""
    from jax.profiler import ProfileData

    data = ProfileData.from_file(str(path))
    events: list[dict] = []
    for pid, plane in enumerate(data.planes):
        events.append({"ph": "M", "pid": pid, "name": "process_name",
                       "args": {"name": plane.name}})
        for tid, line in enumerate(plane.lines):
            events.append({"ph": "M", "pid": pid, "tid": tid, "name": "thread_name",
                           "args": {"name": line.name}})
            for e in line.events:
                if e.duration_ns <= 0:
                    continue
                stats = dict(e.stats)
                events.append({"ph": "X", "pid": pid, "tid": tid, "name": e.name,
                               "ts": e.start_ns / 1e3, "dur": e.duration_ns / 1e3,
                               "args": {k: stats[k] for k in ("hlo_op", "hlo_module")
                                        if k in stats}})
    return events


def load_events(log_dir: str | Path) -> tuple[list[dict], Path]:
    """A captured trace's events: from the `.xplane.pb` where there is one (complete), else from
    the perfetto JSON; with the file read."""
    try:
        path = find_trace(log_dir, XPLANE)
    except FileNotFoundError:
        path = find_trace(log_dir)
        return load_trace(path), path
    return load_xplane(path), path


def load_trace(path: str | Path) -> list[dict]:
    """The `traceEvents` of a (gzipped) Chrome/perfetto JSON trace."""
    path = Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        data = json.load(f)
    events = data.get("traceEvents") if isinstance(data, dict) else data
    if not isinstance(events, list):
        raise ValueError(f"{path}: no traceEvents list")
    return events


def track_names(events: Iterable[dict]) -> tuple[dict, dict]:
    """({pid: process name}, {(pid, tid): thread name}) from the metadata events."""
    procs, threads = {}, {}
    for e in events:
        if e.get("ph") != "M":
            continue
        name = (e.get("args") or {}).get("name", "")
        if e.get("name") == "process_name":
            procs[e.get("pid")] = name
        elif e.get("name") == "thread_name":
            threads[(e.get("pid"), e.get("tid"))] = name
    return procs, threads


def _complete(events: Iterable[dict]):
    for e in events:
        if e.get("ph") == "X" and float(e.get("dur", 0)) > 0:
            yield e


def device_events(events: Sequence[dict]) -> list[dict]:
    """The device's compute events (complete events; see the module docstring)."""
    procs, threads = track_names(events)
    accel = {pid for pid, name in procs.items() if name.startswith(ACCELERATOR_PREFIXES)}
    if accel:
        streams = {k for k, name in threads.items() if k[0] in accel
                   and name.startswith("Stream")}
        if streams:
            return [e for e in _complete(events) if (e.get("pid"), e.get("tid")) in streams]
        return [e for e in _complete(events)
                if e.get("pid") in accel and "hlo_op" in (e.get("args") or {})]
    return [e for e in _complete(events) if "hlo_op" in (e.get("args") or {})]


def track_labels(events: Sequence[dict], picked: Iterable[dict]) -> list[str]:
    """The tracks of the events `picked` as "process thread" names, the threads of a pool (named
    alike but for their ids) as one with their count."""
    procs, threads = track_names(events)
    counts = Counter()
    for p, t in {(e.get("pid"), e.get("tid")) for e in picked}:
        thread = re.sub(r"/-?\d+$", "", str(threads.get((p, t), t)))
        counts[f"{procs.get(p, p)} {thread}"] += 1
    return [f"{k} x{n}" if n > 1 else k for k, n in sorted(counts.items())]


def track_summary(events: Sequence[dict]) -> dict[str, int]:
    """Every track of the trace ("process thread", pools merged as in `track_labels`) with its
    number of complete events: what a trace holds, to see which tracks are the device."""
    procs, threads = track_names(events)
    counts = Counter()
    for e in _complete(events):
        p, t = e.get("pid"), e.get("tid")
        counts[f"{procs.get(p, p)} {re.sub(r'/-?[0-9]+$', '', str(threads.get((p, t), t)))}"] += 1
    return dict(sorted(counts.items()))


def merge_intervals(intervals: Iterable[tuple[float, float]]) -> list[tuple[float, float]]:
    """The union of [start, end) intervals as disjoint sorted intervals (empty ones dropped)."""
    out: list[list[float]] = []
    for s, e in sorted((s, e) for s, e in intervals if e > s):
        if out and s <= out[-1][1]:
            out[-1][1] = max(out[-1][1], e)
        else:
            out.append([s, e])
    return [(s, e) for s, e in out]


def clip(intervals: Iterable[tuple[float, float]], start: float,
         end: float) -> list[tuple[float, float]]:
    """The parts of `intervals` within [start, end)."""
    return [(max(s, start), min(e, end)) for s, e in intervals if min(e, end) > max(s, start)]


def total(intervals: Iterable[tuple[float, float]]) -> float:
    """The length of the union of `intervals`."""
    return sum(e - s for s, e in merge_intervals(intervals))


def intersection(a: Iterable[tuple[float, float]], b: Iterable[tuple[float, float]]) -> float:
    """The length of (union of a) intersected with (union of b)."""
    a, b = merge_intervals(a), merge_intervals(b)
    i = j = 0
    out = 0.0
    while i < len(a) and j < len(b):
        out += max(0.0, min(a[i][1], b[j][1]) - max(a[i][0], b[j][0]))
        if a[i][1] < b[j][1]:
            i += 1
        else:
            j += 1
    return out


def spans(events: Iterable[dict], name: str) -> list[tuple[float, float]]:
    """[start, end) of every complete event called `name` (e.g. a `TraceAnnotation`)."""
    return [(float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in _complete(events)
            if e.get("name") == name]


def idle_profile(events: Sequence[dict], window: str = "phinav/collect",
                 host: str = "phinav/stage2") -> dict:
    """The device's busy time and idle fraction within the span of the annotation `window`
    (its first and last occurrences), and the host time in the annotations `host` (Stage 2).

    Returns wall_s, device_busy_s, idle_fraction (1 - busy / wall), host_s (the union of the
    `host` spans), host_device_busy_s (the part of it during which the device was busy),
    host_spans (how many `host` annotations), device_events (how many within the window),
    tracks (the tracks they ran on) and phases: for each annotation named `host`/<part> (Stage
    2's frames, speaker, landmarks, scorer), its host_s and the device_busy_s within it.
    """
    win = spans(events, window)
    if not win:
        raise ValueError(f"the trace holds no {window!r} event to measure within")
    start, end = min(s for s, _ in win), max(e for _, e in win)
    inside = [e for e in device_events(events)
              if float(e["ts"]) < end and float(e["ts"]) + float(e["dur"]) > start]
    busy = clip(((float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in inside), start, end)
    stage2 = clip(spans(events, host), start, end)
    wall, busy_us = end - start, total(busy)
    phases = {}
    for name in sorted({e["name"] for e in _complete(events)
                        if str(e.get("name", "")).startswith(host + "/")}):
        part = clip(spans(events, name), start, end)
        phases[name[len(host) + 1:]] = {"host_s": total(part) / 1e6,
                                        "device_busy_s": intersection(part, busy) / 1e6}
    return {"wall_s": wall / 1e6, "device_busy_s": busy_us / 1e6,
            "idle_fraction": 1.0 - busy_us / wall if wall > 0 else 0.0,
            "host_s": total(stage2) / 1e6, "host_device_busy_s": intersection(stage2, busy) / 1e6,
            "host_spans": len(stage2), "device_events": len(inside),
            "tracks": track_labels(events, inside), "phases": phases}
