"""``python -m gvx_client snap --render HOST:PORT --volume ID -o out.png [gvx-snap's options]``:
one converged image through the render node (RenderImage), written like gvx-snap writes it
(RGB PNG; ``--depth OUT.raw`` float32 with a JSON sidecar). ``--format gray16`` (MIP, MinIP,
slice) writes the values as a 16-bit grey PNG, ``--format float32`` as a ``.npy`` array
(float32, NaN where nothing was hit), both in stored units with ``OUT.json`` giving the mapping
(``stored = pixel * value_slope + value_intercept``, ``modality = stored * rescale_slope +
rescale_intercept``). Exit status 0 on success, 2 for a usage error, 1 when the node refuses or
fails (or has no frame at all by then), 3 when the image did not converge within ``--timeout``:
the node's newest frame is written then, as gvx-snap writes its last one.

Usage errors are found before connecting, but for two: a ``--clip-box`` that keeps none of the
volume (no thickness along a voxel axis, or outside the volume) is refused with exit 2, as
gvx-snap refuses it, once the CLI knows the volume's geometry (for that it opens a session and
closes it again before asking for the image); and a view the node refuses as INVALID_ARGUMENT
(an unknown preset, eye = centre, a clip plane without a normal, a number out of the node's
range) exits 2 with the node's reason. ``-o`` is named ``*.png`` (``*.npy`` for float32); no
output may be a device or FIFO, or overwrite another. The files are written to temporary names
and renamed together: a failed write leaves none of them."""

from __future__ import annotations

import argparse
import errno
import json
import math
import os
import re
import secrets
import signal
import sys
import time


def _number(s: str) -> float:
    """An argparse type: the whole of `s` as one finite number, as gvx-snap's Number reads it."""
    try:
        x = float(s)
    except ValueError:
        x = math.nan
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"wants a number, not {s!r}")
    return x


def _size(s: str):
    # Digits only, as gvx-snap takes it: "64x64junk", "+64x64" or " 64x64" are not a size.
    m = re.fullmatch(r"([0-9]+)x([0-9]+)", s)
    if not m:
        raise argparse.ArgumentTypeError("--size wants WxH")
    w, h = int(m.group(1)), int(m.group(2))
    if not (0 < w <= 8192 and 0 < h <= 8192):
        raise argparse.ArgumentTypeError("--size wants WxH (at most 8192x8192)")
    return w, h


def _address(s: str) -> str:
    """An argparse type: HOST:PORT with a port from 1 to 65535 (``[v6]:PORT`` too), or a gRPC
    target with a scheme (``unix:PATH``, ``dns:///HOST:PORT``) as given. gRPC itself took a port
    past 65535 modulo 65536 (":99999" connected to 34463) and an empty one as 443."""
    if s.startswith("unix:") or "://" in s:
        return s
    host, _, port = s.rpartition(":")
    if not host or not re.fullmatch(r"[0-9]{1,5}", port) or not 0 < int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"wants HOST:PORT (a port from 1 to 65535), not {s!r}")
    return s


def _numbers(n: int, what: str, names: str):
    """An argparse type: n comma-separated numbers ("--camera wants 9 numbers EYE,CENTER,UP"),
    counted and converted as render.make_view does."""
    def parse(s: str):
        from gvx_client import render  # imported where used, as snap() does
        try:
            v = render._numbers(s.split(","), n, what, names)
        except ValueError:
            v = None
        # Finite ones only, as gvx-snap reads them: nan or inf would reach the node as a view it
        # refuses (make_view itself passes them on, so that the node's own checks can be tested).
        if v is None or not all(math.isfinite(x) for x in v):
            raise argparse.ArgumentTypeError(f"{what} wants {n} numbers {names}") from None
        return v
    return parse


class _Staged:
    """Files written to temporary names beside their paths, then all renamed at once by
    commit(): a failure while writing any of them leaves none of them, nor a temporary file."""

    def __init__(self):
        self.files = []  # (temporary name, path)

    def write(self, path: str, write) -> None:
        # A name no one can guess, created here and only here (O_EXCL follows no link): a
        # predictable name that someone else had planted as a symlink was written through,
        # into the link's target, and the link then renamed onto -o.
        for _ in range(8):
            tmp = f"{path}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
            try:
                os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
                break
            except FileExistsError:
                continue
        else:
            raise FileExistsError(errno.EEXIST, "no free temporary name beside it", path)
        self.files.append((tmp, path))
        write(tmp)

    def write_json(self, path: str, obj) -> None:
        def write(tmp):
            with open(tmp, "w") as j:
                json.dump(obj, j)
        self.write(path, write)

    def commit(self) -> None:
        for tmp, path in self.files:
            os.replace(tmp, path)
        self.files = []

    def discard(self) -> None:
        for tmp, _ in self.files:
            if os.path.exists(tmp):
                os.remove(tmp)
        self.files = []


# Options whose value is a number or a list of numbers that may start with "-": argparse would
# take "-1e3" or "-10,0,0" for an option, so such a value is joined to its option
# ("--level=-1e3", "--clip-box=-10,...") before parsing.
_NUMBER_LISTS = ("--camera", "--clip-box", "--clip-plane")
_NUMBERS = ("--ortho-height", "--window", "--level", "--iso", "--slab", "--quality", "--near",
            "--far", "--timeout")


def _join_number_lists(argv):
    out, it = [], iter(argv)
    for a in it:
        if a in _NUMBER_LISTS or a in _NUMBERS:
            v = next(it, None)
            if v is not None:
                a = f"{a}={v}"
        out.append(a)
    return out


def snap_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m gvx_client snap",
                                description="Render one converged image through a gvx-render node.")
    p.add_argument("--render", required=True, metavar="HOST:PORT", type=_address)
    p.add_argument("--volume", required=True)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--size", type=_size, default=(512, 512))
    p.add_argument("--view", default=None,
                   choices=["anterior", "posterior", "left", "right", "superior", "inferior"])
    p.add_argument("--camera", type=_numbers(9, "--camera", "EYE,CENTER,UP"))
    p.add_argument("--ortho", action="store_true")
    p.add_argument("--ortho-height", type=_number, metavar="MM",
                   help="orthographic view height in mm (implies --ortho; default: fitted)")
    p.add_argument("--mode", default="dvr", choices=["dvr", "mip", "minip", "iso", "slice"])
    p.add_argument("--preset")
    p.add_argument("--window", type=_number)
    p.add_argument("--level", type=_number)
    p.add_argument("--iso", type=_number, help="iso mode's surface (default 300)")
    p.add_argument("--slab", type=_number, help="slice thickness in mm (default 0)")
    p.add_argument("--slab-mode", choices=["mip", "minip", "avg"], help="default mip")
    p.add_argument("--quality", type=_number)
    p.add_argument("--no-shading", action="store_true")
    p.add_argument("--depth", metavar="OUT.raw")
    p.add_argument("--clip-box", type=_numbers(6, "--clip-box", "X0,Y0,Z0,X1,Y1,Z1"), metavar="X0,Y0,Z0,X1,Y1,Z1",
                   help="keep the box between two corners (patient LPS mm); it must keep some "
                        "of the volume")
    p.add_argument("--near", type=_number, metavar="MM",
                   help="draw only what lies at least MM in front of the eye")
    p.add_argument("--far", type=_number, metavar="MM",
                   help="draw only what lies at most MM in front of the eye")
    p.add_argument("--clip-plane", type=_numbers(4, "--clip-plane", "NX,NY,NZ,OFFSET"), metavar="NX,NY,NZ,OFFSET",
                   action="append",
                   help="keep the half-space NX*x + NY*y + NZ*z >= OFFSET (LPS mm)")
    p.add_argument("--format", default="rgb", choices=["rgb", "gray16", "float32"],
                   help="rgb: RGB PNG (default); gray16: 16-bit PNG of the values; float32: .npy "
                        "of the values (gray16/float32: mip, minip, slice; stored units)")
    p.add_argument("--token-file")
    p.add_argument("--tls-ca", help="PEM file of the CA to trust (turns TLS on)")
    p.add_argument("--tls-client-cert", help="PEM client certificate (mutual TLS)")
    p.add_argument("--tls-client-key", help="PEM key of --tls-client-cert")
    p.add_argument("--timeout", type=_number, default=120.0,
                   help="seconds (default 120); not converged by then: the newest frame, exit 3")
    p.add_argument("--stats", action="store_true")
    return p


def parse_snap(argv) -> argparse.Namespace:
    """snap's options as argparse reads them (exits 2 on a usage error it finds)."""
    return snap_parser().parse_args(_join_number_lists([str(a) for a in argv]))


def _check_readable(option: str, path: str) -> bool:
    """True if `path` opens for reading; otherwise says why, naming the option, and False."""
    try:
        with open(path, "rb"):
            return True
    except OSError as e:
        print(f"gvx_client snap: {option} {path}: {e.strerror}", file=sys.stderr)
        return False


def _check_output(option: str, path: str) -> bool:
    """True if `path` can be written as a file: its folder exists and it is not a folder itself.
    Checked before rendering, so that a bad path costs no render and leaves no file."""
    folder = os.path.dirname(os.path.abspath(path))
    why = None
    if os.path.isdir(path):
        why = "is a folder"
    elif os.path.exists(path) and not os.path.isfile(path):
        # A device, FIFO or socket: the rename would replace it (say /dev/null) by a file.
        why = "is not a regular file (a device, FIFO or socket); it is not replaced"
    elif not os.path.isdir(folder):
        why = f"output folder does not exist: {folder}"
    elif not os.access(folder, os.W_OK | os.X_OK):
        why = f"output folder is not writable: {folder}"
    if why:
        print(f"gvx_client snap: {option} {path}: {why}", file=sys.stderr)
    return why is None


def _unread_options(args) -> list:
    """The notes on the options that the chosen mode does not read (rendered all the same), as
    gvx-snap prints them once every check has passed: a script may pass one set of options to
    every mode. Taken before the defaults fill in --iso, --slab and --slab-mode."""
    m = args.mode
    notes = [
        (args.preset is not None, m == "dvr", "--preset (DVR's transfer function)"),
        (args.window is not None or args.level is not None, m in ("mip", "minip", "slice"),
         "--window/--level (MIP, MinIP and slice)"),
        (args.iso is not None, m == "iso", "--iso (iso mode's surface)"),
        (args.slab is not None, m == "slice", "--slab (slice mode)"),
        (args.slab_mode is not None, m == "slice" and (args.slab or 0) > 0,
         "--slab-mode (slice mode with --slab > 0)"),
        (args.no_shading, m in ("dvr", "iso"), "--no-shading (DVR and iso)"),
    ]
    # "warning:", not "note:": the note lines are the store's (what its reader assumed).
    return [f"gvx_client snap: warning: {what} has no effect in {m} mode"
            for given, used, what in notes if given and not used]


def _stage_outputs(staged, args, f):
    """Writes frame f's image (by --format), its .json where it has one, and the depth with its
    .json, to `staged`'s temporary names; the image array."""
    import numpy as np
    from PIL import Image

    if args.format == "rgb":
        img = np.ascontiguousarray(f.rgba[:, :, :3])
        staged.write(args.output, lambda tmp: Image.fromarray(img, "RGB").save(tmp, format="PNG"))
    elif args.format == "gray16":
        img = np.ascontiguousarray(f.value, dtype=np.uint16)
        staged.write(args.output, lambda tmp: Image.fromarray(img).save(tmp, format="PNG"))
    else:
        img = np.ascontiguousarray(f.value, dtype="<f4")

        def write_npy(tmp):
            with open(tmp, "wb") as out:
                np.save(out, img)
        staged.write(args.output, write_npy)
    if args.format != "rgb":
        m = f.message
        meta = {"dims": [img.shape[1], img.shape[0]], "format": args.format,
                "units": "stored", "value_slope": m.value_slope,
                "value_intercept": m.value_intercept, "rescale_slope": m.rescale_slope,
                "rescale_intercept": m.rescale_intercept,
                "no_hit": "0" if args.format == "gray16" else "NaN"}
        staged.write_json(args.output + ".json", meta)
    if args.depth:
        def write_depth(tmp):
            # Through a Python file, whose short writes raise (ndarray.tofile left a file cut
            # short by a full disk or a size limit without a word).
            with open(tmp, "wb") as out:
                out.write(f.depth.astype("<f4").tobytes())
        staged.write(args.depth, write_depth)
        staged.write_json(args.depth + ".json", {"dims": [f.depth.shape[1], f.depth.shape[0]],
                                                 "dtype": "float32", "unit": "mm from eye"})
    return img


def snap(argv) -> int:
    args = parse_snap(argv)
    if args.view is not None and args.camera is not None:
        print("gvx_client snap: --view and --camera both set the camera: give one", file=sys.stderr)
        return 2
    if args.view is None:
        args.view = "anterior"
    if args.clip_plane is not None:
        if len(args.clip_plane) > 1:
            print("gvx_client snap: one --clip-plane only (the renderer has one plane)",
                  file=sys.stderr)
            return 2
        args.clip_plane = args.clip_plane[0]
    if args.window is not None and not args.window > 0:
        print("gvx_client snap: --window must be > 0 (the window width)", file=sys.stderr)
        return 2
    if args.level is not None and args.window is None:
        print("gvx_client snap: --level needs --window W > 0", file=sys.stderr)
        return 2
    unread = _unread_options(args)
    args.iso = 300.0 if args.iso is None else args.iso
    args.slab = 0.0 if args.slab is None else args.slab
    args.slab_mode = args.slab_mode or "mip"
    if args.quality is not None and not args.quality > 0:
        print("gvx_client snap: --quality must be > 0", file=sys.stderr)
        return 2
    if not 0 < args.timeout <= 86400:
        # gRPC's deadline overflows at about 1e10 s and the call then fails at once.
        print("gvx_client snap: --timeout must be > 0 and at most 86400 (seconds)",
              file=sys.stderr)
        return 2
    if args.format != "rgb" and args.mode not in ("mip", "minip", "slice"):
        print(f"gvx_client snap: --format {args.format} needs --mode mip, minip or slice",
              file=sys.stderr)
        return 2
    if bool(args.tls_client_cert) != bool(args.tls_client_key):
        print("gvx_client snap: --tls-client-cert and --tls-client-key go together", file=sys.stderr)
        return 2
    for option, path in (("--tls-ca", args.tls_ca), ("--tls-client-cert", args.tls_client_cert),
                         ("--tls-client-key", args.tls_client_key)):
        if path and not _check_readable(option, path):
            return 2
    token = None
    if args.token_file:
        try:
            with open(args.token_file) as f:
                token = f.readline().strip()
        except (OSError, UnicodeError) as e:
            why = e.strerror if isinstance(e, OSError) else "not a text file"
            print(f"gvx_client snap: --token-file {args.token_file}: {why}", file=sys.stderr)
            return 2
        if not token:
            print(f"gvx_client snap: --token-file {args.token_file}: no token on its first line",
                  file=sys.stderr)
            return 2
        from gvx_client._channel import token_problem

        why = token_problem(token)
        if why:
            print(f"gvx_client snap: --token-file {args.token_file}: {why}", file=sys.stderr)
            return 2
    if not _check_output("-o", args.output):
        return 2
    # The file -o gets, by --format: as gvx-snap does, a name that says another kind is refused.
    suffix = ".npy" if args.format == "float32" else ".png"
    if not args.output.lower().endswith(suffix):
        print(f"gvx_client snap: -o {args.output}: --format {args.format} writes a {suffix} "
              f"file: name it *{suffix}", file=sys.stderr)
        return 2
    if args.depth and not _check_output("--depth", args.depth):
        return 2
    # The .json sidecars too: one that was a folder failed only at its rename, after the image
    # had replaced -o ("nothing written", yet -o was new).
    image_sidecar = [("the -o sidecar", args.output + ".json")] if args.format != "rgb" else []
    sidecars = image_sidecar + ([("the --depth sidecar", args.depth + ".json")] if args.depth
                                else [])
    for what, path in sidecars:
        if not _check_output(what, path):
            return 2
    if args.depth:
        # No output may overwrite another (the image, its .json, the depth, the depth's .json).
        for what, path in [("-o", args.output)] + image_sidecar:
            for other in (args.depth, args.depth + ".json"):
                if os.path.realpath(other) == os.path.realpath(path):
                    print(f"gvx_client snap: --depth {args.depth} would overwrite {what} "
                          f"({path})", file=sys.stderr)
                    return 2
    import grpc
    import numpy as np
    from PIL import Image

    from gvx_client import render

    for name in ("near", "far"):
        mm = getattr(args, name)
        if mm is not None and not (mm > 0 and mm < float("inf")):
            print(f"gvx_client snap: --{name} wants a distance > 0 (mm)", file=sys.stderr)
            return 2
    if args.near is not None and args.far is not None and args.far <= args.near:
        print("gvx_client snap: --far must be beyond --near", file=sys.stderr)
        return 2
    if args.ortho_height is not None and not args.ortho_height > 0:
        print("gvx_client snap: --ortho-height wants a positive number of mm", file=sys.stderr)
        return 2
    try:
        view = render.make_view(size=args.size, view=args.view, camera=args.camera,
                                ortho=args.ortho, ortho_height=args.ortho_height,
                                mode=args.mode, preset=args.preset, window=args.window,
                                level=args.level, iso=args.iso, slab=args.slab,
                                slab_mode=args.slab_mode, quality=args.quality,
                                depth=bool(args.depth), shading=not args.no_shading,
                                clip_box=args.clip_box, clip_plane=args.clip_plane,
                                near=args.near, far=args.far)
    except ValueError as e:
        print(f"gvx_client snap: {e}", file=sys.stderr)
        return 2
    # The node answers with its newest frame when refinement has not finished by timeout_ms
    # (converged = false: exit 3); the call's own deadline (--timeout) leaves it time to send
    # it. The node waits at most 300 s whatever it is asked.
    reserve = min(2.0, 0.1 * args.timeout)
    timeout_ms = max(1, int(min(args.timeout - reserve, 300.0) * 1000))
    t0 = time.monotonic()
    with render.connect(args.render, token=token, tls_ca=args.tls_ca, timeout=args.timeout,
                        tls_cert=args.tls_client_cert, tls_key=args.tls_client_key) as rc:
        if args.clip_box is not None:
            # gvx-snap refuses a box that keeps none of the volume (flat, or outside it) rather
            # than render an empty image; that needs the volume's geometry, which a session's
            # answer carries (RenderImage's comes only with the image).
            try:
                s = rc.open_session(args.volume, client_name="gvx_client snap")
            except grpc.RpcError as e:
                print(f"gvx_client snap: {e.code().name}: {e.details()}", file=sys.stderr)
                # As for RenderImage below: a malformed volume id was exit 2 without --clip-box
                # and 1 with it.
                return 2 if e.code() == grpc.StatusCode.INVALID_ARGUMENT else 1
            s.close()
            lo, hi = render.clip_box_extent(s.info, args.clip_box)
            for k in range(3):
                if not hi[k] > lo[k]:
                    print("gvx_client snap: --clip-box: the box is empty: it has no thickness "
                          f"along {'xyz'[k]} or lies outside the volume", file=sys.stderr)
                    return 2
        for note in unread:
            print(note, file=sys.stderr)
        try:
            f = rc.render_image_frame(args.volume, view,
                                      pixel_format="rgba8" if args.format == "rgb" else args.format,
                                      timeout_ms=timeout_ms)
        except grpc.RpcError as e:
            print(f"gvx_client snap: {e.code().name}: {e.details()}", file=sys.stderr)
            # The node refuses a view it cannot render (an unknown preset, eye = centre, a
            # clip plane with no normal, numbers out of its range) as INVALID_ARGUMENT: a
            # usage error, as gvx-snap's own checks of the same view are.
            return 2 if e.code() == grpc.StatusCode.INVALID_ARGUMENT else 1
        except render.FrameError as e:  # a node that misbehaves: one line, not a traceback
            print(f"gvx_client snap: bad frame from the node: {e}; nothing written",
                  file=sys.stderr)
            return 1
    for note in f.notes:  # an assumed spacing must not pass for a measured one
        print(f"gvx_client snap: note: {note}", file=sys.stderr)
    staged = _Staged()
    try:
        img = _stage_outputs(staged, args, f)
        staged.commit()
    except OSError as e:
        print(f"gvx_client snap: cannot write {e.filename or args.output}: "
              f"{e.strerror or e}; nothing written", file=sys.stderr)
        return 1
    finally:
        staged.discard()  # after any failure, Ctrl-C included: no temporary file is left
    secs = time.monotonic() - t0
    if args.stats:
        print(json.dumps({"converged": f.converged, "seconds": round(secs, 3),
                          "render_ms": f.stats.render_ms, "bytes": f.nbytes,
                          "notes": list(f.notes)}))
    else:
        print(f"gvx_client snap: {args.output} ({img.shape[1]}x{img.shape[0]}) via {args.render}, "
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


def _exit_on_signals() -> None:
    """SIGTERM and SIGHUP end the command as SystemExit(128 + signal) where it stands, so that
    its clean-up runs: a snap killed while it wrote left its temporary files beside -o."""
    def stop(signum, _frame):
        raise SystemExit(128 + signum)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, stop)


if __name__ == "__main__":
    _exit_on_signals()
    sys.exit(main())
