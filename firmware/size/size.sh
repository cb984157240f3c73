#!/usr/bin/env bash
# Builds rigcore and a minimal main for the ESP8266's CPU (xtensa-lx106, picolibc) and checks
# its size against the budget. Usage: size.sh BUILD_DIR. Never links Arduino or board code.
set -euo pipefail

out=${1:?usage: size.sh BUILD_DIR}
here=$(cd "$(dirname "$0")" && pwd)
core="$here/../lib/rigcore"
RAM_BUDGET=$((8 * 1024))    # .data + .bss
FLASH_BUDGET=$((64 * 1024))  # .text + .rodata + .data (initialisers live in flash)

CXX=xtensa-lx106-elf-g++
LD=xtensa-lx106-elf-gcc  # links without libstdc++, which this toolchain does not ship
SIZE=xtensa-lx106-elf-size
specs=$(dpkg -L picolibc-xtensa-lx106-elf 2>/dev/null | grep '/picolibc.specs$' | head -n1 || true)
for tool in "$CXX" "$LD" "$SIZE"; do
  command -v "$tool" >/dev/null || { echo "firmware-size: $tool missing (make setup)" >&2; exit 1; }
done
[ -n "$specs" ] || { echo "firmware-size: picolibc.specs not found (picolibc-xtensa-lx106-elf)" >&2; exit 1; }

mkdir -p "$out/include" "$out/obj"
# The cross build sees jsmn.h and nothing else of the host's include tree.
cp /usr/include/jsmn.h "$out/include/jsmn.h"

flags=(-std=c++17 -Os -mlongcalls -fno-exceptions -fno-rtti -ffunction-sections -fdata-sections
       -fno-threadsafe-statics -Wall -Werror "--specs=$specs" -I "$out/include" -I "$core")
objs=()
for src in "$core"/*.cpp "$here/target_main.cpp"; do
  obj="$out/obj/$(basename "${src%.cpp}").o"
  "$CXX" "${flags[@]}" -c "$src" -o "$obj"
  objs+=("$obj")
done

# Debian's lx106 libgcc lacks the soft-float and some integer helpers (__adddf3, __udivsi3 ...)
# that the ESP8266 core's toolchain ships. Find them with a first link, point them at main so
# the calls resolve, and list them: they are the compiler's runtime, not rigcore's size.
elf="$out/rigcore.elf"
link=("$LD" -Os "--specs=$specs" -nostartfiles -T "$here/target.ld" -Wl,--gc-sections)
"${link[@]}" -Wl,--noinhibit-exec -Wl,--unresolved-symbols=ignore-all "${objs[@]}" -lm \
  -o "$elf.probe" 2>/dev/null || true
missing=$(xtensa-lx106-elf-nm -u "$elf.probe" | awk '{print $2}' | sort | tr '\n' ' ')
defsyms=()
for sym in $missing; do defsyms+=("-Wl,--defsym=$sym=main"); done
"${link[@]}" "${defsyms[@]}" "${objs[@]}" -lm -o "$elf"
rm -f "$elf.probe"

read -r text rodata data bss < <("$SIZE" -A "$elf" | awk '
  $1==".text"{t=$2} $1==".rodata"{r=$2} $1==".data"{d=$2} $1==".bss"{b=$2}
  END{print t+0, r+0, d+0, b+0}')
ram=$((data + bss))
flash=$((text + rodata + data))
printf '%-8s %8s\n' section bytes
printf '%-8s %8d\n' .text "$text" .rodata "$rodata" .data "$data" .bss "$bss"
[ -z "$missing" ] || echo "not counted (compiler runtime the ESP8266 toolchain provides): $missing"
echo "budget: RAM $RAM_BUDGET bytes, flash $FLASH_BUDGET bytes"
echo "rigcore RAM: $ram bytes, flash: $flash bytes"
# The step generator's timer tick, as the interrupt runs it (-O2, inlined): its instruction
# count over all branches bounds the interrupt's cost (README: step-rate ceiling).
printf '#include "stepgen.h"\nrigcore::StepGen g;\nvolatile uint8_t out;\nextern "C" void tick_probe() { out = g.tick(); }\n' \
  > "$out/tick_probe.cpp"
"$CXX" "${flags[@]/-Os/-O2}" -c "$out/tick_probe.cpp" -o "$out/obj/tick_probe.o"
insns=$(xtensa-lx106-elf-objdump -d "$out/obj/tick_probe.o" |
  awk '/<tick_probe>:/{f=1;next} f&&/^$/{exit} f&&/^ +[0-9a-f]+:/{n++} END{print n+0}')
echo "step tick (timer interrupt): $insns instructions over all branches"
if [ "$ram" -gt "$RAM_BUDGET" ] || [ "$flash" -gt "$FLASH_BUDGET" ]; then
  echo "firmware-size: over budget" >&2
  exit 1
fi
