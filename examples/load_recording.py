#!/usr/bin/env python3
"""Load a pumpbench recording (MCAP, JSON messages) into pandas DataFrames.

    pip install mcap pandas
    python3 examples/load_recording.py recordings/pump3-50kpa-5hz.mcap

One DataFrame per topic, one row per message; `/unit/raw_batch` becomes one row per
sample time (t_unit_us) with a column per channel (ch0_counts, ...), as
`pumpbench export` writes it. Every topic has `t_run_s`, the run time (s): the
message's own `t_s` (per raw sample: the batch's `t_s` + k * dt_us), or, for a message
without one (`/log`), its MCAP log time less the run's start. Fields a message leaves
out (e.g. `q_ul_s` before the calibration) are NaN.

`--compare CSV --topic T` checks the DataFrame of T against `pumpbench export`'s CSV of
the same topic (used in CI: tools/ci_analysis.sh).
"""

import argparse
import json
import sys

import pandas as pd
from mcap.reader import make_reader


def _flatten(prefix, value, out):
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}_{k}" if prefix else k, v, out)
    elif isinstance(value, list) and prefix not in ("counts",):
        for i, v in enumerate(value):
            _flatten(f"{prefix}_{i}", v, out)
    else:
        out[prefix] = value


def load(path):
    """Returns ({topic: DataFrame}, metadata {name: {key: value}})."""
    rows = {}
    metadata = {}
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            metadata[m.name] = dict(m.metadata)
        start = metadata.get("run_config", {}).get("start_time_unix_ns")
        f.seek(0)
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages():
            msg = json.loads(message.data)
            t_s = msg.get("t_s")
            if not isinstance(t_s, (int, float)) or t_s != t_s:
                t_s = None
            t_run = t_s if t_s is not None else (
                (message.log_time - int(start)) / 1e9 if start is not None else float("nan"))
            if channel.topic == "/unit/raw_batch":
                n = msg["channel_count"]
                counts = msg["counts"]
                for k in range(len(counts) // n):
                    row = {"t_run_s": t_run + k * msg["dt_us"] * 1e-6,
                           "t_unit_us": msg["t0_us"] + k * msg["dt_us"], "sequence": msg["sequence"]}
                    for c in range(n):
                        row[f"ch{c}_counts"] = counts[k * n + c]
                    rows.setdefault(channel.topic, []).append(row)
                continue
            flat = {"t_run_s": t_run}
            _flatten("", msg, flat)
            rows.setdefault(channel.topic, []).append(flat)
    frames = {t: pd.DataFrame(r) for t, r in rows.items()}
    # Names as `pumpbench export` writes them for the line pressures and volts.
    lp = frames.get("/lines/pressure")
    if lp is not None:
        ren = {}
        for i, line in enumerate(["v1", "c", "v2"]):
            ren[f"measured_kpa_{i}"] = f"measured_{line}_kpa"
            ren[f"model_kpa_{i}"] = f"model_{line}_kpa"
        frames["/lines/pressure"] = lp.rename(columns=ren)
    v = frames.get("/signal/volts")
    if v is not None:
        frames["/signal/volts"] = v.rename(columns={c: f"ch{c.split('_')[1]}_v" for c in v.columns if c.startswith("volts_")})
    st = frames.get("/unit/step")
    if st is not None:
        frames["/unit/step"] = st.rename(columns={c: c[len("lines_"):] for c in st.columns if c.startswith("lines_")})
    return frames, metadata


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording")
    ap.add_argument("--compare", help="a CSV from `pumpbench export` of --topic")
    ap.add_argument("--topic", default="/signal/q_measured")
    a = ap.parse_args()
    frames, metadata = load(a.recording)
    for topic, df in sorted(frames.items()):
        print(f"{topic}: {len(df)} rows, columns {', '.join(df.columns)}")
    cfg = metadata.get("run_config", {})
    if "core_config" in cfg:
        core = json.loads(cfg["core_config"])
        print(f"p0 = {core['drive']['p0_pa'] / 1e3} kPa, f = {core['drive']['freq_hz']} Hz")
    q = frames.get("/signal/q_measured")
    if q is not None and "q_ul_s" in q:
        print(f"mean measured Q over calibrated samples: {q[q.calibrated]['q_ul_s'].mean():.4f} µL/s")
    if a.compare:
        df = frames[a.topic]
        csv = pd.read_csv(a.compare)
        if list(csv.columns) != [c for c in csv.columns if c in df.columns] or len(csv) != len(df):
            print(f"mismatch: CSV {len(csv)} rows {list(csv.columns)}, MCAP {len(df)} rows {list(df.columns)}")
            return 1
        for c in csv.columns:
            x = pd.to_numeric(csv[c], errors="coerce")
            y = pd.to_numeric(df[c], errors="coerce")
            if x.dtype.kind in "fi" and y.dtype.kind in "fi":
                bad = ~(((x - y).abs() <= 1e-9 * (1 + y.abs())) | (x.isna() & y.isna()))
                if bad.any():
                    print(f"mismatch in column {c}: {int(bad.sum())} rows differ")
                    return 1
        print(f"{a.compare} matches {a.topic}: {len(csv)} rows, {len(csv.columns)} columns")
    return 0


if __name__ == "__main__":
    sys.exit(main())
