#!/usr/bin/env python3
"""Independent checks of a pumpbench recording's schemas and time base, with the Python
`mcap` reader and the `jsonschema` validator (Draft 2020-12).

Usage:
    tools/check_recording.py FILE [FILE2]

Checks on FILE:
  - every message validates against its channel's JSON Schema (no null against a number,
    no type arrays, no missing required field, no unknown field);
  - every log time lies after 2020-01-01 on the wall clock;
  - every message with a `t_s` field has log time = start + t_s within 1 ms, where start
    is run_config.start_time_unix_ns (= run_config.start_time_utc); `/log` messages have
    timestamp = log time;
  - `/unit/status` and `/unit/fault` lie inside the run's time range (the first and last
    raw batch, with 1 s of margin);
  - run_config holds start_time_utc, and versions.recording_format is the current one.
With FILE2 (a second run with the same --seed and --start-time on the virtual clock): the
data topics' payloads and log times are identical.

Prints one line per check and "N passed, M failed"; exits 1 on any failure, 2 when a
package is missing.
"""
from __future__ import annotations

import json
import sys
from datetime import datetime

try:
    import jsonschema
    from mcap.reader import make_reader
except ImportError as e:  # pragma: no cover - depends on the environment
    print(f"error: {e}; pip install mcap zstandard jsonschema", file=sys.stderr)
    sys.exit(2)

RECORDING_FORMAT = "3"
JAN_2020_NS = 1_577_836_800 * 10**9
DATA_TOPICS = ["/unit/raw_batch", "/signal/volts", "/signal/delta_p", "/signal/q_measured",
               "/model/q", "/lines/pressure", "/unit/step", "/balance/reading",
               "/unit/status", "/link/gap", "/cycle/qav"]


def read(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        msgs = [(ch.topic, sch, m.publish_time, m.data, m.log_time)
                for sch, ch, m in reader.iter_messages(log_time_order=False)]
    return meta, msgs


def main() -> int:
    results = []

    def check(name, ok, detail=""):
        results.append(bool(ok))
        print(("ok    " if ok else "FAIL  ") + name + (": " + detail if detail else ""))

    path = sys.argv[1]
    meta, msgs = read(path)
    rc = meta.get("run_config", {})
    check("run_config.start_time_utc", "start_time_utc" in rc, rc.get("start_time_utc", "missing"))
    start = int(rc.get("start_time_unix_ns", "0"))
    if "start_time_utc" in rc:
        parsed = datetime.fromisoformat(rc["start_time_utc"].replace("Z", "+00:00"))
        check("start_time_utc = start_time_unix_ns", abs(parsed.timestamp() * 1e9 - start) < 1e4,
              f"{rc['start_time_utc']} vs {start}")
    fmt = meta.get("versions", {}).get("recording_format")
    check("versions.recording_format", fmt == RECORDING_FORMAT, f"{fmt}")

    validators, invalid, examples = {}, 0, []
    early, off, worst = 0, 0, 0.0
    t_batch = []
    unit_times = []
    # Format 3: the core's inputs are logged on the recording's clock (strictly increasing
    # in file order); the time a message is about is its publish time, within 1 ms of
    # start + t_s, and the log time of every other topic.
    inputs = [m[4] for m in msgs if m[0] in ("/unit/step", "/unit/raw_batch", "/balance/reading", "/link/gap")]
    check("the core's inputs' log times strictly increase in file order",
          all(a < b for a, b in zip(inputs, inputs[1:])),
          f"{sum(1 for a, b in zip(inputs, inputs[1:]) if a >= b)} of {len(inputs)} not after the one before")
    others = [m for m in msgs if m[0] not in ("/unit/step", "/unit/raw_batch", "/balance/reading", "/link/gap")]
    check("every other message's log time is its publish time",
          all(m[2] == m[4] for m in others), f"{sum(1 for m in others if m[2] != m[4])} differ")
    for topic, schema, log_time, data, _log in msgs:
        if topic not in validators:
            s = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(s)
            validators[topic] = jsonschema.Draft202012Validator(s)
        value = json.loads(data)
        errs = list(validators[topic].iter_errors(value))
        if errs:
            invalid += 1
            if len(examples) < 5:
                examples.append(f"{topic}: {errs[0].message}")
        if log_time < JAN_2020_NS:
            early += 1
        if topic == "/log":
            ts = value["timestamp"]["sec"] * 10**9 + value["timestamp"]["nsec"]
            d = abs(ts - log_time) * 1e-9
        elif "t_s" in value:
            d = abs(log_time - start - value["t_s"] * 1e9) * 1e-9
            if topic == "/unit/raw_batch":
                t_batch.append(value["t_s"])
            if topic in ("/unit/status", "/unit/fault"):
                unit_times.append((topic, value["t_s"]))
        else:
            d = float("inf")
        if d > 1e-3:
            off += 1
        worst = max(worst, d)
    check("every message validates against its schema", invalid == 0,
          f"{len(msgs)} messages on {len(validators)} topics, {invalid} invalid {examples}")
    check("every log time after 2020", early == 0, f"{early} earlier")
    check("publish time = start + t_s within 1 ms", off == 0, f"{off} off, worst {worst * 1e3:.3f} ms")
    if t_batch:
        lo, hi = min(t_batch) - 1.0, max(t_batch) + 1.0
        outside = [t for _, t in unit_times if not lo <= t <= hi]
        check("status and faults inside the run's time range", not outside,
              f"{len(unit_times)} in [{lo:.2f}, {hi:.2f}] s, {len(outside)} outside")
    part = int(meta.get("split", {}).get("index", "0"))
    if part == 0:
        check("negative run times before the origin (zero reading)", not t_batch or min(t_batch) < 0,
              f"first raw batch at {min(t_batch) if t_batch else 'none'} s")
    else:
        # A later part of a split recording begins at a cycle start, after the origin.
        t0 = float(meta["split"].get("t_start_s", "nan"))
        check("a later part of a split recording starts at its split record's t_start_s",
              not t_batch or min(t_batch) >= t0 - 1.0,
              f"part {part}: first raw batch at {min(t_batch) if t_batch else 'none'} s, t_start_s {t0}")

    if len(sys.argv) > 2:
        _, other = read(sys.argv[2])

        def data(ms):
            out = {}
            for topic, _s, log_time, payload, _log in ms:
                if topic in DATA_TOPICS:
                    out.setdefault(topic, []).append((log_time, payload))
            return {k: sorted(v) for k, v in out.items()}

        a, b = data(msgs), data(other)
        same = [t for t in DATA_TOPICS if a.get(t) == b.get(t)]
        differ = [t for t in DATA_TOPICS if a.get(t) != b.get(t)]
        check("two runs, same seed: identical data payloads", not differ and len(same) >= 8,
              f"{len(same)} topics identical ({sum(len(a.get(t, [])) for t in same)} messages), differ: {differ}")

    passed = sum(results)
    print(f"{passed} passed, {len(results) - passed} failed")
    return 0 if passed == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
