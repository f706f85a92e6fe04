#!/usr/bin/env bash
# CI soak (issue 13): 10 simulated minutes at 10 kHz x 5 channels on the virtual clock
# (about 15 s of CPU), split into 2-minute parts. Fails when the resident memory grows by
# more than 1 MB per hour of bench time after the first minute, or when a sample is lost
# (samples != span x rate + 1, or dropped > 0). Needs no network: the release binary and
# Python 3 only. Usage: tools/soak.sh [BINARY] [DURATION_S]
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:-target/release/pumpbench}"
duration="${2:-600}"
dir="$(mktemp -d "${TMPDIR:-/tmp}/pumpbench-soak-XXXXXX")"
trap 'rm -rf "$dir"' EXIT
python3 tools/memory_bench.py --binary "$bin" --duration "$duration" --dir "$dir" \
  --max-growth-mb-per-h 1 -- --split-every 2min
