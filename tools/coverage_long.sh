#!/usr/bin/env bash
# Coverage of fit's 95 % intervals at the long lengths (docs/ANALYSIS.md §"Coverage at every
# length"): E, η and the chamber's R_hyd fitted to simulated `--sim` recordings (virtual clock,
# the truth ±25 % off nominal) of 10 min and 1 h, over PUMPBENCH_COVERAGE_SEEDS seeds (default
# 20; fewer when the machine is shared). Not in CI (minutes of CPU per seed at 1 h).
#   tools/coverage_long.sh [LENGTHS_S] [SEEDS]      e.g. tools/coverage_long.sh 600,3600 10
# PUMPBENCH_COVERAGE_FIRST_SEED (default 100) starts the seeds elsewhere, to split a long run
# over several processes or sessions.
set -euo pipefail
cd "$(dirname "$0")/.."
lengths="${1:-600,3600}"
seeds="${2:-20}"
out=target/coverage-long.txt
PUMPBENCH_COVERAGE_LENGTHS_S="$lengths" PUMPBENCH_COVERAGE_SEEDS="$seeds" \
  cargo test -q --test fit_recovery the_95_percent_intervals_cover_the_truth_at_long_lengths \
  -- --ignored --nocapture 2>&1 | tee "$out" | grep -E "coverage|goodness|test result|panicked"
echo "full log: $out"
