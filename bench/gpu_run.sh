#!/usr/bin/env bash
# What the GPU machine runs (through the device tool): build the core, the CUDA back end and
# gvx-bench with the CUDA toolkit alone, run the render checks (reference + CPU-vs-CUDA
# parity), the randomized differential check on every device, compute-sanitizer memcheck and
# racecheck on a small scene, then the benchmark.
#   bench/gpu_run.sh [PHANTOM_N] [extra gvx-bench args...]
# Needs only the CUDA toolkit, CMake and ninja (GVX_CORE_ONLY=ON: no GoogleTest, gRPC, VTK).
# gvx-bench generates the N^3 phantom store itself when /tmp/gvx_bench_N.gvx is missing (about
# 25 s at 2048 on 16 cores); each step prints its wall time so the device budget can be read.
set -uo pipefail
T0=$(date +%s)
step() { echo "== $1 (t=$(( $(date +%s) - T0 )) s)"; }
N=${1:-2048}; shift || true
OUT=${OUT:-/tmp/gvx_out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
cmake -S . -B build-gpu -G Ninja -DGVX_CORE_ONLY=ON -DCMAKE_CUDA_ARCHITECTURES=90 >"$OUT/cmake.log" 2>&1 || { tail -30 "$OUT/cmake.log"; exit 1; }
cmake --build build-gpu -j 16 >"$OUT/build.log" 2>&1 || { grep -E "error" "$OUT/build.log" | head -30; exit 1; }
step "render checks (reference, CPU vs CUDA)"
./build-gpu/gvx-render-check --size 64 2>&1 | tee "$OUT/render_check.txt"
step "differential check (random views, CUDA against the reference and the CPU)"
./build-gpu/gvx-render-check --differential 1:60 2>&1 | tee "$OUT/differential.txt" | tail -12
step "compute-sanitizer memcheck"
compute-sanitizer --tool memcheck --error-exitcode 9 ./build-gpu/gvx-render-check --quick >"$OUT/memcheck.txt" 2>&1; echo "memcheck rc=$?"; tail -3 "$OUT/memcheck.txt"
step "compute-sanitizer racecheck"
compute-sanitizer --tool racecheck --error-exitcode 9 ./build-gpu/gvx-render-check --quick >"$OUT/racecheck.txt" 2>&1; echo "racecheck rc=$?"; tail -3 "$OUT/racecheck.txt"
step "gvx-bench"
./build-gpu/gvx-bench --phantom "$N" --store /tmp/gvx_bench_$N.gvx --out "$OUT" "$@" 2>&1 | tee "$OUT/bench.txt"
step "done"
