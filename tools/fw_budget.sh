#!/usr/bin/env bash
# The unit core's per-sample work at 10 kHz × 5 channels, counted in instructions on
# QEMU's emulated Cortex-M3 (firmware/qemu-lm3s6965/src/bin/budget.rs): under
# `-icount shift=7` QEMU's virtual clock advances 128 ns per guest instruction, so SysTick
# counts instructions; the harness calibrates the ratio on a loop of 12 instructions and
# prints instructions per sample in UnitCore::advance, in encoding (the batch frames), and
# the most in one sample period. Deterministic (instructions, not host time): no timing is
# asserted, only that the harness ran and its calibration loop is the 12 instructions it
# assumes. Cycles on a real board are these instructions times its CPI plus wait states
# (firmware/README.md, "Figures"). A few seconds.
# Needs qemu-system-arm and the thumbv7m-none-eabi target; llvm-objdump for the check.
# Usage: tools/fw_budget.sh [--no-build]
set -euo pipefail
cd "$(dirname "$0")/.."
bin=pumpbench-fw-qemu-budget
elf="firmware/target/thumbv7m-none-eabi/release/$bin"
if [ "${1:-}" != "--no-build" ]; then
  (cd firmware && cargo build --release --quiet -p pumpbench-fw-qemu --bin "$bin")
fi
if command -v llvm-objdump > /dev/null; then
  # The calibration loop: subs, 10 nops, bne.
  llvm-objdump -d --no-show-raw-insn "$elf" | python3 -c '
import re, sys
ops = [m.group(1) for m in (re.match(r"\s*[0-9a-f]+:\s+(\S+)", l) for l in sys.stdin) if m]
found = any(ops[i] == "subs" and ops[i+1:i+11] == ["nop"] * 10 and ops[i+11] == "bne"
            for i in range(len(ops) - 11))
sys.exit(0 if found else "fw_budget: the calibration loop is not subs + 10 nops + bne")'
fi
out="$(mktemp "${TMPDIR:-/tmp}/pumpbench-budget-XXXXXX")"
qemu-system-arm -M lm3s6965evb -display none -monitor none -serial "file:$out" \
  -icount shift=7 -kernel "$elf" > /dev/null 2>&1 &
qemu=$!
for _ in $(seq 300); do grep -q "budget: done" "$out" 2>/dev/null && break; sleep 0.1; done
kill "$qemu" 2>/dev/null || true
wait "$qemu" 2>/dev/null || true
cat "$out"
grep -q "budget: done" "$out" || { rm -f "$out"; echo "fw_budget: the harness did not finish in 30 s" >&2; exit 1; }
rm -f "$out"
