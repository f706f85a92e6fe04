#!/usr/bin/env bash
# CI: the reference firmware (firmware/qemu-lm3s6965: the unit core on an LM3S6965) on
# QEMU's emulated board, driven over its UART0 pseudo-terminal by the real host:
#   1. `pumpbench conformance --serial` passes every row (the watchdog.* rows are the vent
#      check: heartbeats stopped → Fault{WatchdogVent} 300–320 ms after the last one on the
#      unit clock, every line vented, queue cleared);
#   2. `pumpbench run --serial … --duration 20` records 1 kHz × 5 channels with no sample
#      dropped, no gap, and no edge reported late (Fault{ScheduleMissed}).
# Needs qemu-system-arm and the thumbv7m-none-eabi target (.ci/run installs both). Builds
# the firmware (its own workspace, firmware/target); uses $PUMPBENCH for the host.
# Usage: tools/ci_firmware.sh
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${PUMPBENCH:-target/release/pumpbench}"
[ -x "$bin" ] || { echo "ci_firmware: $bin is missing (build it, or set PUMPBENCH)" >&2; exit 1; }

(cd firmware && cargo build --release --quiet && cargo clippy --release --quiet -- -D warnings)
elf=firmware/target/thumbv7m-none-eabi/release/pumpbench-fw-qemu
echo "-- firmware image (flash = .vector_table + .text + .rodata + .data, RAM = .data + .bss)"
size -A "$elf" | grep -E '^\.(vector_table|text|rodata|data|bss) '

work="$(mktemp -d "${TMPDIR:-/tmp}/pumpbench-firmware-XXXXXX")"
unit_pid=""
stop_unit() {
  if [ -n "$unit_pid" ]; then kill "$unit_pid" 2>/dev/null || true; wait "$unit_pid" 2>/dev/null || true; fi
  unit_pid=""
}
trap 'stop_unit; rm -rf "$work"' EXIT
start_unit() {
  rm -f "$work/unit"
  tools/qemu-unit.sh --link "$work/unit" --no-build --elf "$elf" > "$work/qemu.out" 2>&1 &
  unit_pid=$!
  for _ in $(seq 100); do [ -e "$work/unit" ] && return 0; sleep 0.1; done
  echo "ci_firmware: the emulated unit did not start" >&2
  cat "$work/qemu.out" >&2
  exit 1
}

echo "-- conformance against the emulated firmware: every row passes"
start_unit
rc=0
timeout 120 "$bin" conformance --serial "$work/unit" > "$work/table.txt" || rc=$?
cat "$work/table.txt"
stop_unit
if [ "$rc" -ne 0 ]; then
  echo "ci_firmware: the emulated firmware failed the conformance suite (exit $rc)" >&2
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
python3 - target/ci/firmware-run.json target/ci/firmware-run.err <<'PY'
import json, sys
summary = json.load(open(sys.argv[1]))
log = open(sys.argv[2]).read()
problems = []
# 5 channels at 1 kHz: samples per channel over the run's span.
if summary["samples"] < 0.95 * 1000 * summary["duration_s"]:
    problems.append(f"{summary['samples']} samples in {summary['duration_s']:.1f} s (< 95 % of 1 kHz)")
for key in ("dropped", "crc_errors", "gaps"):
    if summary[key] != 0:
        problems.append(f"{key} = {summary[key]}")
late = log.count("ScheduleMissed")
if late:
    problems.append(f"{late} edges reported late (Fault{{ScheduleMissed}})")
if problems:
    sys.exit("ci_firmware: " + "; ".join(problems))
print(f"ci_firmware: {summary['samples']} samples per channel in {summary['duration_s']:.1f} s, nothing dropped, no late edge")
PY
