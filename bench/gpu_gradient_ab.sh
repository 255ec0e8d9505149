#!/usr/bin/env bash
# The CUDA DVR gradient, side by side on the GPU machine (through the device tool): "taps"
# (-DGVX_CUDA_GRADIENT=0, six taps through the texture unit's filter, 6 blocks per SM) against
# "texels" (=1, the default: the CPU's arithmetic over 27 point-sampled texels, ray_marcher.h).
# Builds the trees from this checkout, runs the differential check on both, the frame rates
# interleaved (bench/gpu_variants.sh), the render checks and compute-sanitizer memcheck and
# racecheck on the first texels variant. The taps build's texture probes run last, their data
# dumped (GVX_PROBE_DUMP) to $OUT/probe_taps.bin.gz. Each sanitizer run stops after
# GVX_AB_SANITIZER_TIMEOUT seconds (300; rc 124 then).
# GVX_AB_MIN_BLOCKS="4 5 6" builds one texels variant per DVR launch bound (GVX_DVR_MIN_BLOCKS,
# cuda_backend.cu: blocks of 128 threads per SM, so the register cap; default "4", the build's
# own) into the frame rates.
#   bench/gpu_gradient_ab.sh [PHANTOM_N] [ROUNDS]
# Needs only the CUDA toolkit, CMake and ninja. Results also go to $OUT (default /tmp/gvx_out).
set -uo pipefail
N=${1:-2048}; ROUNDS=${2:-2}
OUT=${OUT:-/tmp/gvx_out}
ARCH=${CUDA_ARCH:-90}
T0=$(date +%s)
step() { echo "== $1 (t=$(( $(date +%s) - T0 )) s)"; }
mkdir -p "$OUT"
src=$(pwd)
work=$(mktemp -d /tmp/gvx_gradient_ab.XXXXXX)
trap 'rm -rf "$work"' EXIT
MBS=(${GVX_AB_MIN_BLOCKS:-4})
texels=()
for mb in "${MBS[@]}"; do texels+=("texels_mb$mb"); done
variants=(taps "${texels[@]}")
for v in "${variants[@]}"; do
  mkdir -p "$work/$v"
  if git -C "$src" rev-parse --git-dir >/dev/null 2>&1; then
    git -C "$src" ls-files -co --exclude-standard | grep -v '^build' | tar -C "$src" -cf - -T - | tar -C "$work/$v" -xf -
  else
    tar -C "$src" --exclude='./build*' --exclude='./data' -cf - . | tar -C "$work/$v" -xf -
  fi
done
step "building ${variants[*]}"
flags=(-DGVX_CORE_ONLY=ON -DCMAKE_CUDA_ARCHITECTURES=$ARCH)
jobs=$(( 16 / ${#variants[@]} )); [ "$jobs" -lt 2 ] && jobs=2
pids=()
for v in "${variants[@]}"; do
  if [ "$v" = taps ]; then cflags="-DGVX_CUDA_GRADIENT=0 -DGVX_DVR_MIN_BLOCKS=6"
  else cflags="-DGVX_CUDA_GRADIENT=1 -DGVX_DVR_MIN_BLOCKS=${v#texels_mb}"; fi
  ( cmake -S "$work/$v" -B "$work/$v/build-gpu" -G Ninja "${flags[@]}" "-DCMAKE_CUDA_FLAGS=$cflags" \
      >"$work/$v.cmake.log" 2>&1 &&
    cmake --build "$work/$v/build-gpu" -j $jobs --target gvx-bench gvx-render-check >"$work/$v.build.log" 2>&1 ) &
  pids+=($!)
done
for k in "${!pids[@]}"; do
  wait "${pids[$k]}" || { echo "build of ${variants[$k]} failed"; grep -m 20 error "$work/${variants[$k]}.build.log"; exit 1; }
done
[ "${GVX_AB_BUILD_ONLY:-}" = 1 ] && { step "built (GVX_AB_BUILD_ONLY=1)"; exit 0; }
first=${texels[0]}
for v in "$first" taps; do
  step "differential check, $v"
  "$work/$v/build-gpu/gvx-render-check" --differential 1:60 >"$OUT/differential_$v.txt" 2>&1
  tail -7 "$OUT/differential_$v.txt"
  grep '^FAIL' "$OUT/differential_$v.txt" | cut -c 1-160
done
step "frame rates"
vargs=(); for v in "${variants[@]}"; do vargs+=("$v=$work/$v"); done
GVX_VARIANTS_BUILD=skip bash "$src/bench/gpu_variants.sh" "$N" "$ROUNDS" "${vargs[@]}" |
  tee "$OUT/gradient_variants.txt"
step "render checks, $first"
"$work/$first/build-gpu/gvx-render-check" --size 64 >"$OUT/render_check_texels.txt" 2>&1
echo "render checks rc=$?"
grep cuda "$OUT/render_check_texels.txt" | head -12
for tool in memcheck racecheck; do
  step "compute-sanitizer $tool, $first"
  timeout "${GVX_AB_SANITIZER_TIMEOUT:-300}" \
    compute-sanitizer --tool $tool --error-exitcode 9 "$work/$first/build-gpu/gvx-render-check" --quick \
    >"$OUT/${tool}_texels.txt" 2>&1
  echo "$tool rc=$?"; tail -1 "$OUT/${tool}_texels.txt"
done
step "texture probes, taps (GVX_PROBE_DUMP to \$OUT/probe_taps.bin.gz)"
GVX_PROBE_DUMP="$work/probe_taps.bin" "$work/taps/build-gpu/gvx-render-check" --quick >"$OUT/probe_taps.txt" 2>&1
echo "probe rc=$?"; grep -E '^(combination|smooth field)' "$OUT/probe_taps.txt"
[ -f "$work/probe_taps.bin" ] && gzip -c "$work/probe_taps.bin" >"$OUT/probe_taps.bin.gz"
step "done"
