#!/usr/bin/env bash
# Regenerates the recordings in recordings/ with the commands of recordings/README.md
# (virtual clock, fixed seeds and start time: the same commands give the same files).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q
P=./target/release/pumpbench
S=(--sim-clock virtual --start-time 2026-12-15T10:00:00Z --overwrite --quiet --json)
$P run --sim --pump III --p0-kpa 50 --freq-hz 5 --duration 12 --seed 1 --output recordings/pump3-50kpa-5hz.mcap "${S[@]}"
$P run --sim --pump I --p0-kpa 30 --freq-hz 3 --duration 15 --seed 2 --output recordings/pump1-30kpa-3hz.mcap "${S[@]}"
$P run --sim --pump II --p0-kpa 40 --freq-hz 4 --duration 12 --seed 3 --e-kpa 900 --output recordings/pump2-40kpa-4hz-truth-e900.mcap "${S[@]}"
# Exit code 3: the injected faults lose data, as intended.
$P run --sim --pump III --p0-kpa 30 --freq-hz 5 --duration 12 --seed 4 --sim-corrupt-every 40 --sim-drop-every 97 --output recordings/pump3-30kpa-5hz-faults.mcap "${S[@]}" || [ $? -eq 3 ]
