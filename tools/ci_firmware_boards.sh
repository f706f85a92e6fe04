#!/usr/bin/env bash
# CI: the firmwares for real boards build for their targets, lint clean, and fit.
#   firmware/nucleo-f446re (ST Nucleo-F446RE, STM32F446RE, thumbv7em-none-eabihf):
#   `cargo build --release`, `cargo clippy -- -D warnings`, and flash / RAM from `size -A`
#   against the chip's 512 KiB flash and 128 KiB RAM (RAM here: .data + .bss; the stack
#   takes what is left).
# Nothing runs on hardware here. crates.io only (no git dependencies). About 1–2 min on a
# fresh target dir (firmware/target) with the registry downloaded; seconds when warm.
# Usage: tools/ci_firmware_boards.sh
set -euo pipefail
cd "$(dirname "$0")/.."
target=thumbv7em-none-eabihf
package=pumpbench-fw-nucleo-f446re
rustup target list --installed | grep -qx "$target" || rustup target add "$target"

start=$(date +%s)
(cd firmware && cargo build --release --quiet -p "$package" --target "$target" \
  && cargo clippy --release --quiet -p "$package" -p pumpbench-fw-common --target "$target" -- -D warnings)
echo "ci_firmware_boards: $package built and linted in $(( $(date +%s) - start )) s"

elf="firmware/target/$target/release/$package"
echo "-- $package (flash = .vector_table + .text + .rodata + .data, RAM = .data + .bss)"
size -A "$elf" | grep -E '^\.(vector_table|text|rodata|data|bss) '
size -A "$elf" | python3 -c '
import sys
sec = {}
for line in sys.stdin:
    parts = line.split()
    if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
        sec[parts[0]] = int(parts[1])
flash = sum(sec.get(s, 0) for s in (".vector_table", ".text", ".rodata", ".data"))
ram = sec.get(".data", 0) + sec.get(".bss", 0)
flash_max, ram_max = 512 * 1024, 128 * 1024
print(f"ci_firmware_boards: flash {flash} B of {flash_max} ({100 * flash / flash_max:.1f} %), "
      f"RAM {ram} B of {ram_max} ({100 * ram / ram_max:.1f} %) before the stack")
if flash > flash_max or ram > ram_max - 16 * 1024:
    sys.exit("ci_firmware_boards: the image does not fit (flash, or RAM with 16 KiB left for the stack)")
'

# The edge's code path (firmware/README.md, "Figures"): the compare interrupt's instructions
# to its GPIO write and the longest section with interrupts masked. Printed, not asserted.
if command -v llvm-objdump > /dev/null; then
  llvm-objdump -d --no-show-raw-insn "$elf" | tools/fw_masked_sections.py
fi
