#!/usr/bin/env bash
# Side-by-side frame rates of source variants on the GPU machine (through the device tool): what
# a change to the ray marcher costs, measured in one run on one card.
#   bench/gpu_variants.sh N ROUNDS NAME=SRC_DIR [NAME=SRC_DIR ...]
# Builds gvx-bench of each source tree (GVX_CORE_ONLY, the CUDA toolkit alone) in parallel, then
# renders the N^3 phantom store's orbit at 1920x1080 with each, ROUNDS times, the variants
# interleaved in every round (no dense baseline, no cold jump), and prints a table of fps p50
# and the ray-march kernel's p50 per variant and round. The store is generated once at
# /tmp/gvx_bench_N.gvx (by the first variant) when missing. GVX_VARIANTS_BUILD=only builds and
# stops, =skip runs what an earlier call built (to build while something else runs).
set -uo pipefail
N=$1; ROUNDS=$2; shift 2
ARCH=${CUDA_ARCH:-90}
names=(); dirs=()
for v in "$@"; do names+=("${v%%=*}"); dirs+=("${v#*=}"); done
MODE=${GVX_VARIANTS_BUILD:-}
pids=()
[ "$MODE" = skip ] || echo "== building ${#names[@]} variants"
for i in "${!names[@]}"; do
  [ "$MODE" = skip ] && break
  d=${dirs[$i]}
  ( cmake -S "$d" -B "$d/build-gpu" -G Ninja -DGVX_CORE_ONLY=ON -DCMAKE_CUDA_ARCHITECTURES=$ARCH >"$d/cmake.log" 2>&1 &&
    cmake --build "$d/build-gpu" --target gvx-bench -j 4 >"$d/build.log" 2>&1 ) &
  pids+=($!)
done
for i in "${!pids[@]}"; do
  wait "${pids[$i]}" || { echo "build of ${names[$i]} failed"; grep -E "error" "${dirs[$i]}/build.log" | head -20; exit 1; }
done
[ "$MODE" = only ] && exit 0
store=/tmp/gvx_bench_$N.gvx
[ -f "$store" ] || "${dirs[0]}/build-gpu/gvx-bench" --phantom "$N" --store "$store" --prepare-only
printf "| round | variant | fps p50 1920x1080 | fps p95 | ray-march kernel p50 |\n|---|---|---|---|---|\n"
for r in $(seq 1 "$ROUNDS"); do
  for i in "${!names[@]}"; do
    row=$("${dirs[$i]}/build-gpu/gvx-bench" --store "$store" --sizes 1920x1080 --orbit 2 --no-dense \
          --no-cold-jump 2>&1 | grep -E '^\| 1920x1080 \|' | head -1)
    # | size | fps p50 | fps p95 | fps p50 with image | ... with image, pinned | kernel p50 | ...
    echo "$row" | awk -F'|' -v r="$r" -v n="${names[$i]}" '{printf "| %s | %s | %s | %s | %s |\n", r, n, $3, $4, $7}'
  done
done
