#!/usr/bin/env bash
# Regenerates docs/images/phantom_modes.png, the README's picture: `make run`'s phantom (256 x
# 256 x 320, 1.95 mm voxels) rendered by gvx-snap on the CPU back end in four modes, side by side.
#   GVX_BUILD=build bash docs/images/phantom_modes.sh
set -euo pipefail
B=${GVX_BUILD:-build}
T=$(mktemp -d)
trap 'rm -rf "$T"' EXIT
"$B/gvx-phantom" --dims 256,256,320 --dtype uint16 -q -o "$T/phantom.raw"
"$B/gvx-prefilter" "$T/phantom.raw" -o "$T/phantom.gvx" --quiet
snap() { "$B/gvx-snap" "$T/phantom.gvx" --device cpu --size 384x384 "$@"; }
snap -o "$T/1.png" --view anterior --mode dvr --preset ct-bone
snap -o "$T/2.png" --view anterior --mode mip
snap -o "$T/3.png" --view left --mode dvr --preset ct-soft-tissue
snap -o "$T/4.png" --view anterior --ortho --mode slice
"${PYTHON:-.venv/bin/python}" - "$T" "$(dirname "$0")/phantom_modes.png" <<'PY'
import sys
from pathlib import Path

import numpy as np
from PIL import Image

t, out = Path(sys.argv[1]), Path(sys.argv[2])
row = np.concatenate([np.asarray(Image.open(t / f"{i}.png").convert("RGB")) for i in range(1, 5)], axis=1)
tmp = out.with_suffix(".tmp.png")
Image.fromarray(row).save(tmp, optimize=True)
tmp.replace(out)
PY
