#!/usr/bin/env python3
"""CI check of the README's main job: reads the MCAP file with the Python `mcap`
package and the run's `--json` summary, and checks that every topic is present, that the
message counts match sample rate x duration with nothing dropped, and that the calibrated
Q_av equals the balance's within its standard error.

Usage: tools/check_main_job.py RUN.mcap SUMMARY.json
Prints "N passed, M failed" and exits 1 on any failure.
"""
import json
import sys

from mcap.reader import make_reader

TOPICS = ["/unit/raw_batch", "/signal/volts", "/signal/delta_p", "/signal/q_measured",
          "/model/q", "/lines/pressure", "/unit/step", "/balance/reading", "/link/stats"]


def main() -> int:
    path, summary_path = sys.argv[1], sys.argv[2]
    summary = json.load(open(summary_path, encoding="utf-8"))
    counts, samples = {}, 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        for _schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            # Batches of the zero reading before the run (lines vented) have t_s < 0.
            if channel.topic == "/unit/raw_batch":
                b = json.loads(message.data)
                if b["t_s"] >= 0:
                    samples += len(b["counts"]) // b["channel_count"]
    rate = float(meta["run_config"]["sample_rate_hz"])
    results = []

    def check(name, ok, detail):
        results.append(ok)
        print(("ok    " if ok else "FAIL  ") + name + ": " + detail)

    for t in TOPICS:
        check(f"topic {t}", counts.get(t, 0) > 0, f"{counts.get(t, 0)} messages")
    expected = rate * summary["duration_s"] + 1
    check("samples = rate x duration", abs(samples - expected) <= 1,
          f"{samples} samples in the file, {expected:.0f} expected at {rate:.0f} Hz over {summary['duration_s']:.3f} s")
    check("summary samples = file samples", samples == summary["samples"], f"{summary['samples']} vs {samples}")
    check("nothing dropped", summary["dropped"] == 0 and summary["crc_errors"] == 0,
          f"dropped {summary['dropped']}, CRC errors {summary['crc_errors']}")
    decimated = counts.get("/signal/q_measured", 0)
    check("decimated channels at 100 Hz", abs(decimated - samples / (rate / 100.0)) <= 2,
          f"{decimated} messages for {samples} samples")
    qb, se, qm = summary["q_av_balance_ul_s"], summary["q_av_balance_stderr_ul_s"], summary["q_av_measured_ul_s"]
    check("calibrated Q_av = balance Q_av within its standard error", qb is not None and qm is not None and abs(qm - qb) <= se,
          f"measured {qm} vs balance {qb} +- {se} uL/s")
    passed = sum(results)
    print(f"{passed} passed, {len(results) - passed} failed")
    return 0 if passed == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
