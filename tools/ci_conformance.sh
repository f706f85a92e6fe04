#!/usr/bin/env bash
# CI: the conformance suite over a real pseudo-terminal. Starts `pumpbench sim-unit --pty`
# (a fresh unit each time), runs `pumpbench conformance --serial` against it and expects
# every check to pass (exit 0); then once per deliberate deviation (`sim-unit --deviate`)
# expects exit 1 and a FAIL on the check that names the deviation. Prints every table.
# Builds nothing: uses $PUMPBENCH, else target/release/pumpbench. About 4 s per unit.
# Usage: tools/ci_conformance.sh
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${PUMPBENCH:-target/release/pumpbench}"
if [ ! -x "$bin" ]; then
  echo "ci_conformance: $bin is missing (build it, or set PUMPBENCH)" >&2
  exit 1
fi

work="$(mktemp -d "${TMPDIR:-/tmp}/pumpbench-conformance-XXXXXX")"
unit_pid=""
cleanup() {
  if [ -n "$unit_pid" ]; then kill "$unit_pid" 2>/dev/null || true; wait "$unit_pid" 2>/dev/null || true; fi
  # A scratch folder that will not go never fails the run.
  rm -rf "$work" 2>/dev/null || true
}
trap cleanup EXIT

# Runs the suite against a fresh unit started with the given sim-unit flags; prints the
# table; sets $rc to the suite's exit code and leaves the table in $work/table.txt.
run_against() {
  local port="$work/unit"
  rm -f "$port"
  "$bin" sim-unit --pty --link "$port" "$@" > "$work/unit.out" 2> "$work/unit.err" &
  unit_pid=$!
  for _ in $(seq 100); do [ -e "$port" ] && break; sleep 0.1; done
  if [ ! -e "$port" ]; then
    echo "ci_conformance: sim-unit $* did not start" >&2
    cat "$work/unit.err" >&2
    exit 1
  fi
  rc=0
  timeout 60 "$bin" conformance --serial "$port" > "$work/table.txt" || rc=$?
  cat "$work/table.txt"
  kill "$unit_pid" 2>/dev/null || true
  wait "$unit_pid" 2>/dev/null || true
  unit_pid=""
}

echo "-- the reference unit: every check passes"
run_against
if [ "$rc" -ne 0 ]; then
  echo "ci_conformance: the reference sim-unit failed the suite (exit $rc)" >&2
  exit 1
fi

# deviation → the check that must fail
failed=0
for pair in \
  ignores-watchdog:watchdog.fires \
  acks-start-unconfigured:state.unconfigured.start_now \
  wrong-config-nack:config.p0_above_limit \
  late-edges:start_at.edges \
  batch-gap:sampling.batches \
  accepts-bad-crc:frames.bad_crc \
  limit-before-invalid:config.order.negative_before_limit \
  wrong-version:hello.reply \
  cobs-254:frames.cobs_254 \
  trailing-01:frames.no_trailing_01 \
  unprompted-status:order.status_prompted; do
  deviation="${pair%%:*}"
  check="${pair#*:}"
  echo "-- sim-unit --deviate $deviation: exit 1, $check FAIL"
  run_against --deviate "$deviation"
  if [ "$rc" -ne 1 ]; then
    echo "ci_conformance: --deviate $deviation: exit $rc, expected 1" >&2
    failed=1
  elif ! grep -E "^\| $check +\|.*\| FAIL +\|$" "$work/table.txt" > /dev/null; then
    echo "ci_conformance: --deviate $deviation: $check did not fail" >&2
    failed=1
  fi
done
[ "$failed" -eq 0 ] || exit 1
echo "ci_conformance: the reference passes, every deviation is caught"
