#!/usr/bin/env bash
# CI for the analysis commands (docs/ANALYSIS.md): export of every per-sample topic of the
# committed recordings, checked against the Python example that loads the same recording
# into pandas with the `mcap` package; fit with uncertainties on the recordings and jointly.
# Called from .ci/run with $PUMPBENCH, the binary `cargo test --workspace` built (test profile,
# opt-level 2); without it, builds and uses the release binary.
set -euo pipefail
cd "$(dirname "$0")/.."
# pyarrow for pandas' read_parquet (a wheel: about 20-60 s to install).
python3 -m pip install --quiet --disable-pip-version-check --root-user-action=ignore mcap zstandard pandas pyarrow
bin="${PUMPBENCH:-}"
if [ -z "$bin" ]; then
  cargo build --release -q
  bin=./target/release/pumpbench
fi
out=target/ci/analysis
mkdir -p "$out"
rec=recordings/pump3-30kpa-5hz-faults.mcap

echo "== pumpbench export vs examples/load_recording.py (pandas)"
for topic in /signal/q_measured /model/q /signal/delta_p /signal/volts /lines/pressure /unit/raw_batch /unit/step /balance/reading; do
  csv="$out/$(echo "$topic" | tr / _).csv"
  "$bin" export "$rec" --topic "$topic" --format csv --output "$csv" --overwrite
  python3 examples/load_recording.py "$rec" --compare "$csv" --topic "$topic" | tail -n 1
done
"$bin" export "$rec" --topic /signal/q_measured --topic /model/q --output - > "$out/two-topics.csv"
head -n 3 "$out/two-topics.csv"

echo "== export --format parquet: a folder of exports read as one pandas table (examples/read_exports.py)"
rm -rf "$out/parquet"
mkdir -p "$out/parquet"
for r in recordings/pump3-50kpa-5hz.mcap recordings/pump1-30kpa-3hz.mcap; do
  "$bin" export "$r" --topic /signal/q_measured --topic /model/q --format parquet --quiet \
    --output "$out/parquet/$(basename "$r" .mcap).parquet"
done
python3 examples/read_exports.py "$out/parquet" | tee "$out/parquet.txt"
grep -q "calibrated: boolean" "$out/parquet.txt"
grep -q "t_run_s: Float64" "$out/parquet.txt"

echo "== fit with uncertainties: each recording, then all jointly"
"$bin" fit recordings --each --quiet --table "$out/fits.csv" --overwrite
"$bin" fit recordings/pump3-50kpa-5hz.mcap recordings/pump1-30kpa-3hz.mcap recordings/pump3-30kpa-5hz-faults.mcap \
  --quiet --output "$out/fitted.toml" --overwrite
"$bin" model --config "$out/fitted.toml" --p0-kpa 50 --freq-hz 5 > /dev/null
echo "== import of a Tektronix capture written from the model, then fit (tests/cli/import.rs)"
cargo test -q --workspace --test cli import::

echo "== coverage of the 95 % intervals over 20 seeds at 15 s and 2 min, and at 2 min with the trace thinned to an eighth (slow, ignored in the normal suite)"
# The long lengths (10 min, 1 h) are tools/coverage_long.sh, not CI.
cargo test -q --workspace --test fit_recovery -- --ignored --nocapture \
  the_95_percent_intervals_cover_the_truth_at_15_s the_95_percent_intervals_cover_the_truth_at_2_min \
  the_95_percent_intervals_cover_the_truth_when_thinned \
  | grep -E "^coverage|test result"

echo "== analysis checks done"
