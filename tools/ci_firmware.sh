#!/usr/bin/env bash
# CI: the reference firmware (firmware/qemu-lm3s6965: the unit core on an LM3S6965) on
# QEMU's emulated board, driven over its UART0 pseudo-terminal by the real host:
#   1. `pumpbench conformance --serial` passes every row (the watchdog.* rows are the vent
#      check: heartbeats stopped → Fault{WatchdogVent} 300–320 ms after the last one on the
#      unit clock, every line vented, queue cleared);
#   2. `pumpbench run --serial … --duration 20` records 1 kHz × 5 channels with no sample
#      dropped, no CRC error, no gap, and the firmware reports every edge it applied late
#      (Fault{ScheduleMissed} for each edge more than one sample period after its due time
#      on the unit clock, none for an edge on time).
# The emulator's timing is the host's: QEMU runs the busy-polling firmware on one host
# core, and when the host deschedules it for longer than a sample period, edges fall late
# on the unit clock. That is not the firmware's fault, so the step checks what the
# firmware can be held to: the run's late edges are counted and each must be reported,
# and a conformance row whose bound is a time on the unit clock (TIMING_ROWS) that fails
# is run again, up to 3 attempts in all, each attempt printed. Any other failing row
# fails the step at once.
# Needs qemu-system-arm, the thumbv7m-none-eabi target (.ci/run installs both) and the
# Python mcap package. Builds the firmware (its own workspace, firmware/target); uses
# $PUMPBENCH for the host.
# Usage: tools/ci_firmware.sh
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${PUMPBENCH:-target/release/pumpbench}"
[ -x "$bin" ] || { echo "ci_firmware: $bin is missing (build it, or set PUMPBENCH)" >&2; exit 1; }

(cd firmware && cargo build --release --quiet && cargo clippy --release --quiet -- -D warnings)
# The timer-driven edges of the Nucleo firmware (firmware/common/src/edges.rs) against the
# unit core, with a simulated compare timer and a main loop whose passes come up to three
# sample periods apart: host tests (~20 s on a fresh target dir, under 1 s to run).
(cd firmware && cargo test --quiet -p pumpbench-fw-common --target "$(rustc -vV | sed -n 's/^host: //p')")
elf=firmware/target/thumbv7m-none-eabi/release/pumpbench-fw-qemu
echo "-- firmware image (flash = .vector_table + .text + .rodata + .data, RAM = .data + .bss)"
size -A "$elf" | grep -E '^\.(vector_table|text|rodata|data|bss) '

# The core's per-sample work at 10 kHz × 5 channels in instructions, counted under
# QEMU's -icount (tools/fw_budget.sh; deterministic, printed, not asserted; ~3 s).
tools/fw_budget.sh --no-build

# QEMU runs under the real-time FIFO policy where the machine allows it (root or
# CAP_SYS_NICE), so that the host and other processes do not deschedule it: without it,
# on a loaded 2-core machine, start_at.edges failed in 3 of 3 attempts (edges 4–9 ms
# late); with it, the kernel's real-time throttling (sched_rt_runtime_us, 50 ms in every
# second for a busy thread) is what remains.
rt=""
if chrt -f 10 true 2>/dev/null; then
  rt="chrt -f 10"
  echo "-- QEMU runs under SCHED_FIFO priority 10"
else
  echo "-- no real-time priority for QEMU here (chrt -f refused): its edges come late more often"
fi

work="$(mktemp -d "${TMPDIR:-/tmp}/pumpbench-firmware-XXXXXX")"
unit_pid=""
stop_unit() {
  if [ -n "$unit_pid" ]; then kill "$unit_pid" 2>/dev/null || true; wait "$unit_pid" 2>/dev/null || true; fi
  unit_pid=""
}
trap 'stop_unit; rm -rf "$work" 2>/dev/null || true' EXIT
start_unit() {
  rm -f "$work/unit"
  $rt tools/qemu-unit.sh --link "$work/unit" --no-build --elf "$elf" > "$work/qemu.out" 2>&1 &
  unit_pid=$!
  for _ in $(seq 100); do [ -e "$work/unit" ] && return 0; sleep 0.1; done
  echo "ci_firmware: the emulated unit did not start" >&2
  cat "$work/qemu.out" >&2
  exit 1
}

echo "-- conformance against the emulated firmware: every row passes"
TIMING_ROWS="start_at.edges watchdog.fires watchdog.rearm watchdog.kept_alive"
passed=0
for attempt in 1 2 3; do
  start_unit
  rc=0
  timeout 120 "$bin" conformance --serial "$work/unit" > "$work/table.txt" || rc=$?
  stop_unit
  cat "$work/table.txt"
  if [ "$rc" -eq 0 ]; then passed=1; break; fi
  failed="$(awk -F'|' '$(NF-1) ~ /FAIL/ { gsub(/ /, "", $2); print $2 }' "$work/table.txt")"
  if [ -z "$failed" ]; then
    echo "ci_firmware: the conformance suite failed without a failing row (exit $rc)" >&2
    exit 1
  fi
  for row in $failed; do
    case " $TIMING_ROWS " in
      *" $row "*) ;;
      *) echo "ci_firmware: the emulated firmware failed conformance row $row" >&2; exit 1 ;;
    esac
  done
  echo "-- attempt $attempt: only rows bound by the unit clock failed ($(echo $failed)); QEMU was descheduled by its host"
done
if [ "$passed" -ne 1 ]; then
  echo "ci_firmware: the timing rows failed in 3 attempts" >&2
  exit 1
fi

echo "-- a 20-s run over the emulated firmware's serial port"
start_unit
mkdir -p target/ci
timeout 60 "$bin" run --serial "$work/unit" --q-av-ul-s 0.5 --mean-factor 1 --duration 20 \
  --output target/ci/firmware-run.mcap --overwrite --quiet --json \
  > target/ci/firmware-run.json 2> target/ci/firmware-run.err
stop_unit
cat target/ci/firmware-run.json
python3 - target/ci/firmware-run.json target/ci/firmware-run.mcap <<'PY'
import json, sys
from mcap.reader import make_reader

summary = json.load(open(sys.argv[1]))
problems = []
# 5 channels at 1 kHz: samples per channel over the run's span.
if summary["samples"] < 0.95 * 1000 * summary["duration_s"]:
    problems.append(f"{summary['samples']} samples in {summary['duration_s']:.1f} s (< 95 % of 1 kHz)")
for key in ("dropped", "crc_errors", "gaps"):
    if summary[key] != 0:
        problems.append(f"{key} = {summary[key]}")

edges, missed, dt_us = [], 0, None
with open(sys.argv[2], "rb") as f:
    reader = make_reader(f)
    # The unit's step periods are whole microseconds the host configured: the run's,
    # round(1e6 / freq_hz) (host-core's sequencer), and the zero reading's 100 ms. A period
    # estimated from the edges themselves is off by tens of µs with QEMU's jitter, and that
    # error times the edge index (up to ~60) misplaces the late edges' due times by more
    # than a sample period; so the edges only pick which configured period a segment ran.
    periods_us = [100_000]
    for record in reader.iter_metadata():
        if record.name == "run_config":
            drive = json.loads(record.metadata["core_config"])["drive"]
            periods_us.append(round(1e6 / drive["freq_hz"]))
    for _, channel, message in reader.iter_messages(
        topics=["/unit/step", "/unit/fault", "/unit/raw_batch"], log_time_order=True
    ):
        d = json.loads(message.data)
        if channel.topic == "/unit/step":
            edges.append((d["t_unit_us"], d["step_index"], d["cycle_index"]))
        elif channel.topic == "/unit/fault":
            missed += d["code"] == "ScheduleMissed"
        elif dt_us is None:
            dt_us = d["dt_us"]

# Table segments: runs of sequence edges whose (cycle, step) increases; a vent or command
# edge (step 255) or a restart ends one. Edge k = cycle·N + step falls at t0 + k·step on
# the unit clock; t0 is the earliest the segment allows (an edge is never early).
segments, current = [], []
for t, step, cycle in edges:
    if step == 255 or (current and (cycle, step) <= current[-1][1:]):
        if current:
            segments.append(current)
        current = []
    if step != 255:
        current.append((t, step, cycle))
if current:
    segments.append(current)
command_edges = sum(1 for _, step, _ in edges if step == 255)
late = []
for seg in segments:
    if len(seg) < 2:
        continue
    n = max(step for _, step, _ in seg) + 1
    ks = [cycle * n + step for _, step, cycle in seg]
    # The configured period under which the segment's edges are least late (median).
    def lateness(step_us):
        t0 = min(t - k * step_us for (t, _, _), k in zip(seg, ks))
        return [t - t0 - k * step_us for (t, _, _), k in zip(seg, ks)]
    step_us = min(periods_us, key=lambda p: sorted(lateness(p))[len(seg) // 2])
    late += lateness(step_us)
# Due times are placed by the segment's least late edge, so an edge's lateness here is its
# true lateness less that edge's (≥ 0, a few hundred µs at most on QEMU): more than a sample
# period here is surely late; one the firmware may rightly call late is at least half one.
surely_late = sum(1 for x in late if x > dt_us + 100)
maybe_late = sum(1 for x in late if x > dt_us // 2)
print(f"ci_firmware: {len(late)} sequence edges, {surely_late} more than one sample period "
      f"({dt_us} µs) late on the unit clock (latest {max(late, default=0) / 1000:.1f} ms), "
      f"{missed} reported late by the firmware (Fault{{ScheduleMissed}})")
if not surely_late <= missed <= maybe_late + command_edges:
    problems.append(f"{surely_late} to {maybe_late} sequence edges were late but the firmware "
                    f"reported {missed} (Fault{{ScheduleMissed}})")
if problems:
    sys.exit("ci_firmware: " + "; ".join(problems))
print(f"ci_firmware: {summary['samples']} samples per channel in {summary['duration_s']:.1f} s, "
      "nothing dropped, every late edge reported")
PY
