"""``python -m gvx_client snap --render HOST:PORT --volume ID -o out.png [gvx-snap's options]``:
one converged image through the render node (RenderImage), written like gvx-snap writes it
(RGB PNG; ``--depth OUT.raw`` float32 with a JSON sidecar). Exit status 0 on success, 2 for a
usage error, 1 when the node refuses or fails."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _size(s: str):
    try:
        w, h = (int(x) for x in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError("--size wants WxH")
    if not (0 < w <= 8192 and 0 < h <= 8192):
        raise argparse.ArgumentTypeError("--size wants WxH (at most 8192x8192)")
    return w, h


def _camera(s: str):
    v = [float(x) for x in s.split(",")]
    if len(v) != 9:
        raise argparse.ArgumentTypeError("--camera wants 9 numbers EYE,CENTER,UP")
    return v


def snap_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m gvx_client snap",
                                description="Render one converged image through a gvx-render node.")
    p.add_argument("--render", required=True, metavar="HOST:PORT")
    p.add_argument("--volume", required=True)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--size", type=_size, default=(512, 512))
    p.add_argument("--view", default="anterior",
                   choices=["anterior", "posterior", "left", "right", "superior", "inferior"])
    p.add_argument("--camera", type=_camera)
    p.add_argument("--ortho", action="store_true")
    p.add_argument("--mode", default="dvr", choices=["dvr", "mip", "minip", "iso", "slice"])
    p.add_argument("--preset")
    p.add_argument("--window", type=float)
    p.add_argument("--level", type=float)
    p.add_argument("--iso", type=float, default=300.0)
    p.add_argument("--slab", type=float, default=0.0)
    p.add_argument("--slab-mode", default="mip", choices=["mip", "minip", "avg"])
    p.add_argument("--quality", type=float)
    p.add_argument("--no-shading", action="store_true")
    p.add_argument("--depth", metavar="OUT.raw")
    p.add_argument("--token-file")
    p.add_argument("--tls-ca")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds (default 120)")
    p.add_argument("--stats", action="store_true")
    return p


def snap(argv) -> int:
    args = snap_parser().parse_args(argv)
    if args.level is not None and not (args.window and args.window > 0):
        print("gvx_client snap: --level needs --window W > 0", file=sys.stderr)
        return 2
    import grpc
    import numpy as np
    from PIL import Image

    from gvx_client import render

    token = None
    if args.token_file:
        with open(args.token_file) as f:
            token = f.readline().strip()
    view = render.make_view(size=args.size, view=args.view, camera=args.camera, ortho=args.ortho,
                            mode=args.mode, preset=args.preset, window=args.window,
                            level=args.level, iso=args.iso, slab=args.slab,
                            slab_mode=args.slab_mode, quality=args.quality,
                            depth=bool(args.depth), shading=not args.no_shading)
    t0 = time.monotonic()
    with render.connect(args.render, token=token, tls_ca=args.tls_ca, timeout=args.timeout) as rc:
        try:
            f = rc.render_image_frame(args.volume, view)
        except grpc.RpcError as e:
            print(f"gvx_client snap: {e.code().name}: {e.details()}", file=sys.stderr)
            return 1
    rgb = np.ascontiguousarray(f.rgba[:, :, :3])
    tmp = f"{args.output}.tmp-{os.getpid()}"
    Image.fromarray(rgb, "RGB").save(tmp, format="PNG")
    os.replace(tmp, args.output)
    if args.depth:
        f.depth.astype("<f4").tofile(args.depth)
        with open(args.depth + ".json", "w") as j:
            json.dump({"dims": [f.rgba.shape[1], f.rgba.shape[0]], "dtype": "float32",
                       "unit": "mm from eye"}, j)
    secs = time.monotonic() - t0
    if args.stats:
        print(json.dumps({"converged": f.converged, "seconds": round(secs, 3),
                          "render_ms": f.stats.render_ms, "bytes": f.nbytes}))
    else:
        print(f"gvx_client snap: {args.output} ({rgb.shape[1]}x{rgb.shape[0]}) via {args.render}, "
              f"{'converged' if f.converged else 'NOT converged'}, {secs:.2f} s", file=sys.stderr)
    return 0 if f.converged else 3


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m gvx_client snap --render HOST:PORT --volume ID -o OUT.png [options]\n"
              "       python -m gvx_client snap --help")
        return 0 if argv else 2
    if argv[0] == "snap":
        return snap(argv[1:])
    print(f"gvx_client: unknown command {argv[0]!r} (known: snap)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
