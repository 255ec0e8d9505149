"""Render service benchmark: end-to-end latency from a view update to the frame received (and,
separately, to the frame decoded), frames per second streamed while interacting (an orbit of
view updates), and bytes per frame, over loopback against real gvx-brickstore and gvx-render
processes. Prints tables.

    GVX_BUILD=build-svc .venv/bin/python bench/render_service_bench.py [--device cpu]
        [--sizes 1920x1080,640x360] [--seconds 5] [--dims 128] [--brick 32] [--store S.gvx]
        [--jpeg-threads 1,0] [--per-frame] [--jpeg-breakdown FRAME.png]

Times: "received" is when the Frame message has arrived in the client (bytes in, protobuf
parsed, before the image is decoded; the issue's target); "decoded" adds Pillow's decode to
(h, w, 4) uint8 as gvx_client does. Server-side figures are the ones the frame carries
(stats.render_ms, stats.encode_ms, stats.misses).

Latency: one update at a time, each sent after the previous one's answering frame arrived
(median and 90th percentile). Streaming: a sender thread sends orbit updates at --rate per
second for --seconds while frames are read as they come; fps = frames received / seconds;
"stream p50" = update sent -> its first frame received, while streaming. Bytes per frame: the
encoded image as sent (JPEG while moving; "PNG KB" is the converged lossless frame).
--jpeg-threads runs everything once per value with the render node started with
GVX_JPEG_THREADS set to it (0: the node's default, one strip encoder thread per core; 1: one
plain JPEG, the encoder before strips), so the rows compare side by side in one run.
--jpeg-breakdown: gvx-jpeg-bench on one frame (encode times), then Pillow's decode of the
one-strip and the strip-joined JPEG (the pixels must be equal) and the Frame message sizes.
"""

from __future__ import annotations

import argparse
import io
import math
import os
import platform
import queue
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
from gvx_client.render import pb  # noqa: E402
from run_stack import start, stop  # noqa: E402  (servers: start waits for "listening")


def orbit_camera(info, angle):
    import numpy as np

    m = np.asarray(info.patient_matrix, dtype=np.float64).reshape(4, 4)
    dims = list(info.volume.dims)
    c = (m @ np.array([(d - 1) / 2 for d in dims] + [1.0]))[:3]
    ext = np.linalg.norm(m[:3, :3] @ np.array(dims, dtype=np.float64))
    r = ext * 1.9
    eye = c + r * np.array([math.sin(angle), -math.cos(angle), 0.15])
    return [*eye, *c, 0, 0, 1]


class TimedStream:
    """One Interact stream on an open session, driven directly so that each Frame message is
    stamped when it arrives (perf_counter, on the thread that reads the stream) before anything
    decodes it. ``send`` stamps each update as it is queued."""

    def __init__(self, rc, session):
        self.session = session
        self._q = queue.Queue()
        self._box = queue.Queue()
        self.sent_at = {}
        self._seq = 0
        self._call = rc.stub.Interact(self._requests())
        threading.Thread(target=self._pump, daemon=True).start()

    def _requests(self):
        while True:
            u = self._q.get()
            if u is None:
                return
            yield u

    def _pump(self):
        try:
            for msg in self._call:
                self._box.put((time.perf_counter(), msg))
        except Exception as e:  # noqa: BLE001 (cancelled at the end, or a real failure)
            self._box.put((time.perf_counter(), e))
        self._box.put((time.perf_counter(), None))

    def send(self, **kw):
        u = render.make_view(**kw)
        self._seq += 1
        u.sequence = self._seq
        u.session_id = self.session.session_id
        self.sent_at[u.sequence] = time.perf_counter()
        self._q.put(u)
        return u.sequence

    def next(self, timeout=120):
        """(arrival time, Frame message)."""
        t, msg = self._box.get(timeout=timeout)
        if msg is None or isinstance(msg, Exception):
            raise RuntimeError(f"stream ended: {msg}")
        return t, msg

    def close(self):
        self._q.put(None)
        self._call.cancel()


def pct(xs, p):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p * len(xs)))] if xs else float("nan")


def measure(rc, vid, size, seconds, rate, n_latency, per_frame):
    s = rc.open_session(vid)
    info = s.info
    st = TimedStream(rc, s)
    # Warm up: converge once so the cache holds what the orbit needs (steady interaction).
    t0 = time.perf_counter()
    st.send(size=size, camera=orbit_camera(info, 0.0))
    while True:
        _, m = st.next()
        if m.converged:
            png_kb = len(m.image) / 1024
            break
    converge_s = time.perf_counter() - t0
    # Latency, one update at a time.
    rows = []
    for i in range(n_latency):
        seq = st.send(size=size, camera=orbit_camera(info, 0.05 * (i + 1)))
        while True:
            t_recv, m = st.next()
            if m.sequence == seq:
                break
        f = render.decode_frame(m)
        t_dec = time.perf_counter()
        t_sent = st.sent_at[seq]
        rows.append({"recv": (t_recv - t_sent) * 1e3, "dec": (t_dec - t_sent) * 1e3,
                     "decode": (t_dec - t_recv) * 1e3, "render": m.stats.render_ms,
                     "encode": m.stats.encode_ms, "misses": m.stats.misses,
                     "msg_kb": m.ByteSize() / 1024, "img_kb": len(m.image) / 1024,
                     "wire": f"{m.width}x{m.height}", "enc": pb.ImageEncoding.Name(m.encoding)[15:],
                     "shape": f.rgba.shape})
    # Streaming while interacting.
    stop = threading.Event()
    sent = [0]

    def sender():
        k = 0
        nxt = time.perf_counter()
        while not stop.is_set():
            st.send(size=size, camera=orbit_camera(info, 1.0 + 0.02 * k))
            k += 1
            sent[0] = k
            nxt += 1.0 / rate
            time.sleep(max(0.0, nxt - time.perf_counter()))

    frames, nbytes, seqs, shapes, stream_lat = 0, 0, set(), set(), []
    first_seq = st._seq + 1
    th = threading.Thread(target=sender, daemon=True)
    t0 = time.perf_counter()
    th.start()
    while time.perf_counter() - t0 < seconds:
        t_recv, m = st.next()
        if m.sequence < first_seq:
            continue  # the last latency sample's refinement
        frames += 1
        nbytes += len(m.image)
        if m.sequence not in seqs:
            stream_lat.append((t_recv - st.sent_at[m.sequence]) * 1e3)
        seqs.add(m.sequence)
        shapes.add((m.width, m.height))
        render.decode_frame(m)  # a viewer decodes every frame it shows
    dt = time.perf_counter() - t0
    stop.set()
    th.join()
    st.close()
    s.close()
    if per_frame:
        print(f"per frame, {size[0]}x{size[1]}, one update at a time:")
        print(f"{'#':>3} {'recv ms':>8} {'decoded ms':>10} {'render ms':>9} {'encode ms':>9} "
              f"{'misses':>6} {'msg KB':>7} {'wire':>10} {'enc':>5}")
        for i, r in enumerate(rows):
            print(f"{i:>3} {r['recv']:>8.1f} {r['dec']:>10.1f} {r['render']:>9.2f} {r['encode']:>9.2f} "
                  f"{r['misses']:>6d} {r['msg_kb']:>7.1f} {r['wire']:>10} {r['enc']:>5}")
    col = lambda k: [r[k] for r in rows]  # noqa: E731
    return {
        "size": f"{size[0]}x{size[1]}",
        "sent": f"{sent[0] / dt:.0f}/s",
        "recv50": pct(col("recv"), 0.5), "recv90": pct(col("recv"), 0.9),
        "dec50": pct(col("dec"), 0.5),
        "render50": pct(col("render"), 0.5), "encode50": pct(col("encode"), 0.5),
        "stream50": pct(stream_lat, 0.5),
        "fps": frames / dt,
        "wire": "/".join(f"{w}x{h}" for w, h in sorted(shapes)[:2]) + ("/..." if len(shapes) > 2 else ""),
        "kb": nbytes / max(frames, 1) / 1024,
        "msg_kb": pct(col("msg_kb"), 0.5),
        "png_kb": png_kb,
        "conv": converge_s,
        "answered": len(seqs),
    }


def jpeg_breakdown(build, png, reps):
    """Encode (gvx-jpeg-bench), Pillow decode and message sizes for one frame."""
    import numpy as np
    from PIL import Image, features

    out = Path(tempfile.mkdtemp(prefix="gvx-jpeg-"))
    try:
        subprocess.run([build / "gvx-jpeg-bench", png, "--reps", str(reps), "--out-dir", out], check=True)
        print(f"\nPillow {Image.__version__} (libjpeg-turbo {features.version('libjpeg_turbo')}) on the same frame, "
              f"median of {reps}; Pillow decode as gvx_client does it (to an RGBA ndarray) and the JPEG decode alone:")
        print(f"{'JPEG':>10} {'KB':>6} {'Frame msg KB':>12} {'parse ms':>8} {'decode ms':>9} "
              f"{'decode to RGBA ndarray ms':>25}")
        names = ("one_strip", "strips")
        data = {n: (out / f"{n}.jpg").read_bytes() for n in names}
        wire, times = {}, {n: ([], [], []) for n in names}
        for n in names:
            im = Image.open(io.BytesIO(data[n]))
            msg = pb.Frame(frame_number=1, sequence=1, encoding=pb.IMAGE_ENCODING_JPEG,
                           pixel_format=pb.PIXEL_FORMAT_RGBA8, width=im.width, height=im.height,
                           image=data[n], view_width=im.width, view_height=im.height)
            msg.stats.render_ms = 3.0
            wire[n] = msg.SerializeToString()
        pixels = {}
        for _ in range(reps):  # interleaved, so both files see the same machine
            for n in names:
                parse, dec, full = times[n]
                t = time.perf_counter()
                pb.Frame.FromString(wire[n])
                t1 = time.perf_counter()
                Image.open(io.BytesIO(data[n])).load()
                t2 = time.perf_counter()
                pixels[n] = np.asarray(Image.open(io.BytesIO(data[n])).convert("RGBA"))
                t3 = time.perf_counter()
                parse.append((t1 - t) * 1e3)
                dec.append((t2 - t1) * 1e3)
                full.append((t3 - t2) * 1e3)
        for n in names:
            parse, dec, full = times[n]
            print(f"{n:>10} {len(data[n]) / 1024:>6.1f} {len(wire[n]) / 1024:>12.1f} {pct(parse, 0.5):>8.3f} "
                  f"{pct(dec, 0.5):>9.2f} {pct(full, 0.5):>25.2f}")
        same = np.array_equal(pixels["one_strip"], pixels["strips"])
        print(f"Pillow decodes the strip-joined JPEG to the same pixels as the one-strip JPEG: {same}")
        if not same:
            raise SystemExit("strip-joined JPEG decodes differently")
    finally:
        shutil.rmtree(out, ignore_errors=True)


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
    ap.add_argument("--jpeg-threads", default="0",
                    help="comma list of GVX_JPEG_THREADS values for the node (0: its default)")
    ap.add_argument("--per-frame", action="store_true", help="print every latency sample")
    ap.add_argument("--jpeg-breakdown", default="", metavar="FRAME.png",
                    help="also time encode/decode of this frame (gvx-jpeg-bench, Pillow)")
    args = ap.parse_args()
    build = Path(os.environ.get("GVX_BUILD", ROOT / "build"))
    work = Path(tempfile.mkdtemp(prefix="gvx-render-bench-"))
    procs = []
    rows = []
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
        for jt in args.jpeg_threads.split(","):
            # start() passes this process's environment on to the node.
            if int(jt) > 0:
                os.environ["GVX_JPEG_THREADS"] = jt
            else:
                os.environ.pop("GVX_JPEG_THREADS", None)
            rn, rn_port = start([build / "gvx-render", "--brickstore", f"127.0.0.1:{bs_port}", "--listen",
                                 "127.0.0.1:0", "--device", args.device], work / f"rn{jt}.log")
            os.environ.pop("GVX_JPEG_THREADS", None)
            procs.append(rn)
            rc = render.connect(f"127.0.0.1:{rn_port}", timeout=120)
            for sz in args.sizes.split(","):
                r = measure(rc, vid, tuple(int(x) for x in sz.split("x")), args.seconds, args.rate,
                            args.latency_samples, args.per_frame)
                r["jt"] = "default" if int(jt) <= 0 else jt
                rows.append(r)
            rc.close()
            rn.terminate()
            rn.wait(timeout=10)
            procs.remove(rn)
        print(f"machine: {platform.node()} {platform.platform()}, {os.cpu_count()} cores; "
              f"gvx-render --device {args.device}; "
              f"{('store ' + Path(args.store).name) if args.store else f'{d}^3 uint16 phantom, {args.brick}^3 bricks, zstd'}; "
              f"loopback; orbit at {args.rate:.0f} updates/s for {args.seconds:.0f} s")
        print("latency: one update at a time, sent -> Frame received (recv) / decoded (dec); render and "
              "encode ms from the frame's stats; stream p50: sent -> first frame, while streaming")
        print(f"{'view size':>10} {'jpeg thr':>8} {'sent':>5} {'recv p50':>8} {'p90':>6} {'dec p50':>7} "
              f"{'render':>6} {'encode':>6} {'stream p50':>10} {'frames/s':>8} {'wire size':>10} "
              f"{'KB/frame':>8} {'msg KB':>6} {'answered':>8} {'PNG KB':>6} {'converge s':>10}")
        for r in rows:
            print(f"{r['size']:>10} {r['jt']:>8} {r['sent']:>5} {r['recv50']:>8.1f} {r['recv90']:>6.1f} "
                  f"{r['dec50']:>7.1f} {r['render50']:>6.1f} {r['encode50']:>6.2f} {r['stream50']:>10.1f} "
                  f"{r['fps']:>8.1f} {r['wire']:>10} {r['kb']:>8.1f} {r['msg_kb']:>6.1f} "
                  f"{r['answered']:>8d} {r['png_kb']:>6.0f} {r['conv']:>10.2f}")
        if args.jpeg_breakdown:
            jpeg_breakdown(build, args.jpeg_breakdown, 30)
    finally:
        stop(procs, timeout=5)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
