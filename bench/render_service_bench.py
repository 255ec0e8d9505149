"""Render service benchmark: end-to-end latency from a view update to the frame received, frames
per second streamed while interacting (an orbit of view updates), and bytes per frame, over
loopback against real gvx-brickstore and gvx-render processes. Prints a table.

    GVX_BUILD=build-svc .venv/bin/python bench/render_service_bench.py [--device cpu]
        [--sizes 1920x1080,640x360] [--seconds 5] [--dims 128] [--brick 32]

Latency: one update at a time, each sent after the previous one's first frame arrived
(median and 90th percentile of update -> first frame answering it). Streaming: a sender thread
sends orbit updates at --rate per second for --seconds while frames are read as they come;
fps = frames received / seconds. Bytes per frame: the encoded image as sent (JPEG while
moving; "PNG KB" is the converged lossless frame at the end).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "client"))
sys.path.insert(0, str(ROOT / "tests"))

from gvx_client import render  # noqa: E402
from run_stack import start  # noqa: E402  (starts a server, waits for its "listening" line)


def orbit_camera(info, angle):
    import numpy as np

    m = np.asarray(info.patient_matrix, dtype=np.float64).reshape(4, 4)
    dims = list(info.volume.dims)
    c = (m @ np.array([(d - 1) / 2 for d in dims] + [1.0]))[:3]
    ext = np.linalg.norm(m[:3, :3] @ np.array(dims, dtype=np.float64))
    r = ext * 1.9
    eye = c + r * np.array([math.sin(angle), -math.cos(angle), 0.15])
    return [*eye, *c, 0, 0, 1]


def measure(rc, vid, size, seconds, rate, n_latency):
    s = rc.open_session(vid)
    info = s.info
    # Warm up: converge once so the cache holds what the orbit needs (steady interaction).
    s.set_view(size=size, camera=orbit_camera(info, 0.0))
    it = s.frames(timeout=120)
    png_kb, t0 = None, time.monotonic()
    for f in it:
        if f.converged:
            png_kb = f.nbytes / 1024
            break
    converge_s = time.monotonic() - t0
    # Latency, one update at a time.
    lat = []
    for i in range(n_latency):
        t = time.perf_counter()
        seq = s.set_view(size=size, camera=orbit_camera(info, 0.05 * (i + 1)))
        for f in it:
            if f.sequence == seq:
                lat.append((time.perf_counter() - t) * 1e3)
                break
    # Streaming while interacting.
    stop = threading.Event()
    sent = [0]

    def sender():
        k = 0
        nxt = time.perf_counter()
        while not stop.is_set():
            s.set_view(size=size, camera=orbit_camera(info, 1.0 + 0.02 * k))
            k += 1
            sent[0] = k
            nxt += 1.0 / rate
            time.sleep(max(0.0, nxt - time.perf_counter()))

    frames, nbytes, seqs, shapes = 0, 0, set(), set()
    th = threading.Thread(target=sender, daemon=True)
    t0 = time.perf_counter()
    th.start()
    for f in it:
        if time.perf_counter() - t0 >= seconds:
            break
        frames += 1
        nbytes += f.nbytes
        seqs.add(f.sequence)
        shapes.add(f.rgba.shape[1::-1])
    dt = time.perf_counter() - t0
    stop.set()
    th.join()
    s.close()
    lat.sort()
    return {
        "size": f"{size[0]}x{size[1]}",
        "sent": f"{sent[0] / dt:.0f}/s",
        "lat50": lat[len(lat) // 2],
        "lat90": lat[min(len(lat) - 1, int(0.9 * len(lat)))],
        "fps": frames / dt,
        "wire": "/".join(f"{w}x{h}" for w, h in sorted(shapes)[:2]) + ("/..." if len(shapes) > 2 else ""),
        "kb": nbytes / max(frames, 1) / 1024,
        "png_kb": png_kb or float("nan"),
        "conv": converge_s,
        "answered": len(seqs),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", default="1920x1080,640x360")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=60.0, help="view updates per second")
    ap.add_argument("--latency-samples", type=int, default=20)
    ap.add_argument("--dims", type=int, default=128)
    ap.add_argument("--brick", type=int, default=32)
    ap.add_argument("--store", default="", help="serve this existing .gvx instead of a new phantom")
    args = ap.parse_args()
    build = Path(os.environ.get("GVX_BUILD", ROOT / "build"))
    work = Path(tempfile.mkdtemp(prefix="gvx-render-bench-"))
    procs = []
    try:
        root = work / "root"
        root.mkdir()
        d = args.dims
        if args.store:
            vid = Path(args.store).stem
            try:  # the brick store serves regular files only (no symlinks)
                os.link(Path(args.store).resolve(), root / f"{vid}.gvx")
            except OSError:
                shutil.copy(args.store, root / f"{vid}.gvx")
        else:
            subprocess.run([build / "gvx-phantom", "--dims", f"{d},{d},{d}", "--quiet", "-o", work / "ph.raw"], check=True)
            vid = f"ph{d}"
            subprocess.run([build / "gvx-prefilter", work / "ph.raw", "-o", root / f"{vid}.gvx", "--brick",
                            str(args.brick), "--codec", "zstd", "--quiet"], check=True)
        bs, bs_port = start([build / "gvx-brickstore", "--root", root, "--listen", "127.0.0.1:0"], work / "bs.log")
        procs.append(bs)
        rn, rn_port = start([build / "gvx-render", "--brickstore", f"127.0.0.1:{bs_port}", "--listen",
                             "127.0.0.1:0", "--device", args.device], work / "rn.log")
        procs.append(rn)
        rc = render.connect(f"127.0.0.1:{rn_port}", timeout=120)
        rows = [measure(rc, vid, tuple(int(x) for x in sz.split("x")), args.seconds, args.rate,
                        args.latency_samples) for sz in args.sizes.split(",")]
        rc.close()
        print(f"machine: {platform.node()} {platform.platform()}, {os.cpu_count()} cores; "
              f"gvx-render --device {args.device}; "
              f"{('store ' + Path(args.store).name) if args.store else f'{d}^3 uint16 phantom, {args.brick}^3 bricks, zstd'}; "
              f"loopback; orbit at {args.rate:.0f} updates/s for {args.seconds:.0f} s")
        print(f"{'view size':>10} {'sent':>6} {'latency p50 ms':>15} {'p90 ms':>7} {'frames/s':>9} "
              f"{'wire size':>10} {'KB/frame':>9} {'views answered':>15} {'PNG KB':>7} {'converge s':>11}")
        for r in rows:
            print(f"{r['size']:>10} {r['sent']:>6} {r['lat50']:>15.1f} {r['lat90']:>7.1f} {r['fps']:>9.1f} "
                  f"{r['wire']:>10} {r['kb']:>9.1f} {r['answered']:>15d} {r['png_kb']:>7.0f} {r['conv']:>11.2f}")
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
