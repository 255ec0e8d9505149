#!/usr/bin/env bash
# `make run`: the main job on the embedded default. Generates a CT-like phantom, pre-filters it
# into a brick store, prints its summary, renders it with gvx-snap, then runs the whole stack
# on loopback (brick store + render node) and renders the same view through the services.
set -euo pipefail
B=${GVX_BUILD:-build}
D=${DATA:-data}
mkdir -p "$D"
if [ ! -f "$D/phantom.raw" ]; then
  "$B/gvx-phantom" --dims 256,256,320 --dtype uint16 -o "$D/phantom.raw"
fi
"$B/gvx-prefilter" "$D/phantom.raw" -o "$D/phantom.gvx" --codec zstd
"$B/gvx-inspect" "$D/phantom.gvx"
if [ -x "$B/gvx-snap" ]; then
  "$B/gvx-snap" "$D/phantom.gvx" -o "$D/phantom_dvr.png" --view anterior --mode dvr --preset ct-bone --size 512x512
  "$B/gvx-snap" "$D/phantom.gvx" -o "$D/phantom_mip.png" --view anterior --mode mip --size 512x512
  echo "renders: $D/phantom_dvr.png $D/phantom_mip.png"
fi
if [ -x "$B/gvx-brickstore" ] && [ -x "$B/gvx-render" ]; then
  "${PYTHON:-.venv/bin/python}" tests/run_stack.py "$B" "$D/phantom.gvx" "$D/phantom_service.png"
fi
