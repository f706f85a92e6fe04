#!/usr/bin/env bash
# CI soak (issue 13): 30 simulated minutes at 10 kHz x 5 channels on the virtual clock, in
# one file (the recorder's memory does not grow with the file). Fails when the resident
# memory grows by more than 1 MB per hour of bench time over the second half (the
# allocator settles in the first minutes), or when a sample is lost (samples != span x
# rate + 1, or dropped > 0). Needs no network: a built binary and Python 3 only.
# Usage: tools/soak.sh [BINARY] [DURATION_S] [-- MORE RUN FLAGS, e.g. --split-every 5min]
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:-target/release/pumpbench}"
duration="${2:-1800}"
shift $(( $# < 2 ? $# : 2 ))
[ "${1:-}" = "--" ] && shift
dir="$(mktemp -d "${TMPDIR:-/tmp}/pumpbench-soak-XXXXXX")"
trap 'rm -rf "$dir" 2>/dev/null || true' EXIT
python3 tools/memory_bench.py --binary "$bin" --duration "$duration" --dir "$dir" \
  --start-s "$((duration / 2))" --max-growth-mb-per-h 1 -- "$@"
