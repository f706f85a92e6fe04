#!/usr/bin/env python3
"""Memory and CPU of a long virtual-clock run (issue 13: runs that last a day).

Runs `pumpbench run --sim --sim-clock virtual` for DURATION seconds of bench time (default
one hour at 10 kHz x 5 channels), samples the process's resident memory (VmRSS in
/proc/PID/status) while it runs, and reports it at the start (after the first minute of
bench time), the middle and the end, the growth per hour of bench time after the first
minute, and the CPU seconds (user + system, from wait4) per simulated hour.

Bench time is read from the recording's size, which grows in proportion to it (the
recorder writes every sample): bench time of a sample = duration x bytes so far / final
bytes. With --split-every or --split-size the bytes of every part count.

    tools/memory_bench.py                                  # 1 h, 10 kHz, target/release/pumpbench
    tools/memory_bench.py --duration 86400                 # 24 h of bench time
    tools/memory_bench.py --duration 600 --max-growth-mb-per-h 1   # the CI soak (tools/soak.sh)
    tools/memory_bench.py --repeat 3                       # medians over three runs

Exit status: 0, 1 when --max-growth-mb-per-h is exceeded or a sample was lost
(samples != span x rate + 1, or dropped > 0), 2 when the run itself failed.
"""

import argparse
import glob
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time


def rss_kb(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def recorded_bytes(output):
    stem, _ = os.path.splitext(output)
    total = 0
    for p in set(glob.glob(glob.escape(stem) + "-*.mcap") + [output]):
        try:
            total += os.path.getsize(p)
        except OSError:
            pass
    return total


def one_run(args, workdir, n):
    output = os.path.join(workdir, f"bench-{n}.mcap")
    cmd = [
        args.binary, "run", "--sim", "--sim-clock", "virtual",
        "--sample-rate-hz", str(args.sample_rate_hz),
        "--duration", str(args.duration),
        "--seed", str(args.seed),
        "--quiet", "--json", "--overwrite", "--output", output,
    ] + args.extra
    out_path = os.path.join(workdir, f"bench-{n}.json")
    with open(out_path, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.PIPE)
        samples = []  # (bytes, rss_kb)
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid != 0:
                break
            r = rss_kb(proc.pid)
            b = recorded_bytes(output)
            if r is not None:
                samples.append((b, r))
            time.sleep(args.interval_s)
    code = os.waitstatus_to_exitcode(status)
    proc.returncode = code
    stderr = proc.stderr.read().decode(errors="replace")
    cpu_s = usage.ru_utime + usage.ru_stime
    with open(out_path) as f:
        text = f.read()
    if code not in (0, 3) or not text.strip():
        sys.stderr.write(stderr)
        print(f"the run failed (exit {code}): {' '.join(cmd)}", file=sys.stderr)
        sys.exit(2)
    summary = json.loads(text)
    final = recorded_bytes(output)
    if not args.keep:
        stem, _ = os.path.splitext(output)
        for p in set(glob.glob(glob.escape(stem) + "-*.mcap") + [output]):
            if os.path.exists(p):
                os.remove(p)
    return summary, samples, final, cpu_s


def at(samples, final, duration, t_s):
    """RSS (kB) of the first sample at or after bench time t_s."""
    for b, r in samples:
        if final > 0 and duration * b / final >= t_s:
            return r, duration * b / final
    b, r = samples[-1]
    return r, duration * b / max(final, 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--binary", default="target/release/pumpbench")
    ap.add_argument("--duration", type=float, default=3600.0, help="bench time, s (default 3600)")
    ap.add_argument("--sample-rate-hz", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=1, help="runs; medians are reported")
    ap.add_argument("--interval-s", type=float, default=0.05, help="RSS sampling period, wall s")
    ap.add_argument("--max-growth-mb-per-h", type=float, default=None,
                    help="fail (exit 1) when RSS grows faster than this after --start-s")
    ap.add_argument("--start-s", type=float, default=60.0,
                    help="bench time of the 'start' figure, s (default 60: after the first minute)")
    ap.add_argument("--dir", default=None, help="where the recordings go (default: a temporary folder)")
    ap.add_argument("--keep", action="store_true", help="keep the recordings")
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    ap.add_argument("--series", default=None, help="write `bench_s rss_kb` of every sample to this file")
    ap.add_argument("extra", nargs="*", help="more `run` flags after --, e.g. -- --split-every 10min")
    args = ap.parse_args()
    if args.duration < 2 * args.start_s or args.start_s < 0:
        ap.error("--duration must be at least twice --start-s (the start is excluded)")
    workdir = args.dir or tempfile.mkdtemp(prefix="pumpbench-membench-")
    os.makedirs(workdir, exist_ok=True)
    runs = []
    for n in range(args.repeat):
        summary, samples, final, cpu_s = one_run(args, workdir, n)
        if not samples:
            print("no RSS sample was taken (the run ended too fast)", file=sys.stderr)
            sys.exit(2)
        if args.series:
            with open(args.series if args.repeat == 1 else f"{args.series}.{n}", "w") as f:
                for b, r in samples:
                    f.write(f"{args.duration * b / max(final, 1):.1f} {r}\n")
        # The last sample of the run proper: before the summary and footer are written.
        start, t_start = at(samples, final, args.duration, args.start_s)
        mid, t_mid = at(samples, final, args.duration, args.duration / 2)
        end, t_end = at(samples, final, args.duration, args.duration * 0.98)
        span_h = max(t_end - t_start, 1e-9) / 3600.0
        # Least-squares slope of RSS over bench time after the first minute (less sensitive
        # to one step of the allocator than end - start).
        pts = [(args.duration * b / max(final, 1), r / 1024.0) for b, r in samples]
        pts = [p for p in pts if t_start <= p[0] <= t_end]
        if len(pts) >= 3:
            mt = sum(p[0] for p in pts) / len(pts)
            mr = sum(p[1] for p in pts) / len(pts)
            sxx = sum((p[0] - mt) ** 2 for p in pts)
            slope = sum((p[0] - mt) * (p[1] - mr) for p in pts) / sxx * 3600.0 if sxx > 0 else 0.0
        else:
            slope = float("nan")
        expected = round(summary["duration_s"] * args.sample_rate_hz) + 1
        runs.append({
            "rss_start_mb": start / 1024.0,
            "rss_middle_mb": mid / 1024.0,
            "rss_end_mb": end / 1024.0,
            "rss_peak_mb": max(r for _, r in samples) / 1024.0,
            "growth_mb_per_h": (end - start) / 1024.0 / span_h,
            "slope_mb_per_h": slope,
            "cpu_s": cpu_s,
            "cpu_s_per_simulated_h": cpu_s / (args.duration / 3600.0),
            "samples": summary["samples"],
            "expected_samples": expected,
            "dropped": summary["dropped"],
            "bytes": final,
            "rss_samples": len(samples),
        })
    keys = runs[0].keys()
    med = {k: statistics.median(r[k] for r in runs) for k in keys}
    fig = {
        "duration_s": args.duration,
        "sample_rate_hz": args.sample_rate_hz,
        "runs": len(runs),
        "extra_flags": args.extra,
        **med,
    }
    if args.json:
        print(json.dumps(fig))
    else:
        print(f"bench time {args.duration:.0f} s at {args.sample_rate_hz} Hz x 5 channels, "
              f"{len(runs)} run(s), medians; flags: {' '.join(args.extra) or '(none)'}")
        print(f"RSS start ({args.start_s:.0f} s) {med['rss_start_mb']:.2f} MB, middle {med['rss_middle_mb']:.2f} MB, "
              f"end {med['rss_end_mb']:.2f} MB, peak {med['rss_peak_mb']:.2f} MB")
        print(f"growth after {args.start_s:.0f} s {med['growth_mb_per_h']:.3f} MB per hour of bench time "
              f"(end - start; least-squares slope {med['slope_mb_per_h']:.3f} MB/h)")
        print(f"CPU {med['cpu_s']:.1f} s = {med['cpu_s_per_simulated_h']:.1f} s per simulated hour")
        print(f"samples {med['samples']:.0f} (expected {med['expected_samples']:.0f}), dropped {med['dropped']:.0f}, "
              f"{med['bytes'] / 1e6:.0f} MB recorded")
    failed = False
    for r in runs:
        if r["samples"] != r["expected_samples"] or r["dropped"] > 0:
            print(f"FAIL: samples {r['samples']} (expected {r['expected_samples']}), dropped {r['dropped']}",
                  file=sys.stderr)
            failed = True
        if args.max_growth_mb_per_h is not None and r["growth_mb_per_h"] > args.max_growth_mb_per_h:
            print(f"FAIL: RSS grew {r['growth_mb_per_h']:.3f} MB per hour > {args.max_growth_mb_per_h} "
                  f"(start {r['rss_start_mb']:.2f} MB, end {r['rss_end_mb']:.2f} MB)", file=sys.stderr)
            failed = True
    if not args.dir:
        try:
            os.rmdir(workdir)
        except OSError:
            pass
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
