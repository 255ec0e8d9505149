"""Brick store throughput on loopback: bricks/s and MB/s that N concurrent fetchers pull from
one gvx-brickstore, with the store in the page cache (one warm-up pass first).

Makes its own stores (gvx-phantom + gvx-prefilter, uint16) in a temporary folder, starts the
server on a free 127.0.0.1 port, and prints one table row per (codec, brick size, fetcher
kind). Fetchers are processes (one channel each, so Python's GIL is not the limit) or threads
sharing one channel, or "raw" processes that receive the messages without parsing them. MB/s counts payload bytes as sent (stored, possibly compressed); "decoded
MB/s" counts the voxels they stand for.

    GVX_BUILD=build .venv/bin/python bench/brickstore_bench.py [--dims 256] [--fetchers 8]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUILD = Path(os.environ.get("GVX_BUILD", ROOT / "build"))


def all_keys(vol):
    keys = []
    for l, lv in enumerate(vol.levels):
        for z in range(lv.bricks[2]):
            for y in range(lv.bricks[1]):
                for x in range(lv.bricks[0]):
                    keys.append((l, x, y, z))
    return keys


def fetch_loop(addr, vid, keys, batch, seconds, start_at, raw=False):
    """One fetcher: cycles over `keys` in batches until `seconds` pass; returns (bricks, bytes).
    raw: receive the serialized BrickPayload messages without parsing them (the transport's
    ceiling; bytes then include the few bytes of header fields per brick)."""
    from gvx_client import brickstore

    c = brickstore.connect(addr, timeout=60)
    if raw:
        call = c.channel.unary_stream("/gvx.brickstore.v1.BrickStore/FetchBricks",
                                      request_serializer=brickstore.pb.FetchBricksRequest.SerializeToString,
                                      response_deserializer=None)
    list(c.fetch_bricks(vid, keys[:batch]))  # connect + warm
    while time.time() < start_at:
        time.sleep(0.001)
    n = nbytes = 0
    i = 0
    end = time.time() + seconds
    while time.time() < end:
        ks = [keys[(i + j) % len(keys)] for j in range(batch)]
        i = (i + batch) % len(keys)
        if raw:
            req = brickstore.pb.FetchBricksRequest(
                volume_id=vid, keys=[brickstore.pb.BrickKey(level=k[0], x=k[1], y=k[2], z=k[3]) for k in ks])
            for m in call(req, timeout=60):
                n += 1
                nbytes += len(m)
            continue
        for p in c.fetch_payloads(vid, ks):
            n += 1
            nbytes += len(p.data)
    c.close()
    return n, nbytes


def _proc_entry(args, q):
    q.put(fetch_loop(*args))


def measure(addr, vid, keys, fetchers, kind, batch, seconds):
    start_at = time.time() + 1.0
    args = (addr, vid, keys, batch, seconds, start_at, kind == "raw")
    results = []
    if kind in ("process", "raw"):
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        procs = [ctx.Process(target=_proc_entry, args=(args, q)) for _ in range(fetchers)]
        for p in procs:
            p.start()
        results = [q.get(timeout=seconds + 120) for _ in procs]
        for p in procs:
            p.join(timeout=30)
    else:
        lock = threading.Lock()

        def body():
            r = fetch_loop(*args)
            with lock:
                results.append(r)

        ts = [threading.Thread(target=body) for _ in range(fetchers)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
    n = sum(r[0] for r in results)
    b = sum(r[1] for r in results)
    return n / seconds, b / seconds


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dims", type=int, default=256)
    ap.add_argument("--fetchers", type=int, default=8)
    ap.add_argument("--batch", type=int, default=64, help="keys per FetchBricks call")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--bricks", default="32,64")
    ap.add_argument("--codecs", default="none,zstd")
    ap.add_argument("--kinds", default="process,thread,raw")
    a = ap.parse_args()
    sys.path.insert(0, str(ROOT / "client"))
    from gvx_client import brickstore

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = tmp / "root"
        root.mkdir()
        raw = tmp / "ph.raw"
        d = a.dims
        subprocess.run([BUILD / "gvx-phantom", "--dims", f"{d},{d},{d}", "--quiet", "-o", raw], check=True)
        vols = []
        for codec in a.codecs.split(","):
            for brick in a.bricks.split(","):
                vid = f"ph{d}_{codec}_b{brick}"
                subprocess.run([BUILD / "gvx-prefilter", raw, "-o", root / f"{vid}.gvx", "--brick", brick,
                                "--codec", codec, "--quiet"], check=True)
                vols.append((vid, codec, int(brick)))
        log = open(tmp / "server.log", "wb")
        srv = subprocess.Popen([BUILD / "gvx-brickstore", "--root", root, "--listen", "127.0.0.1:0",
                                "--max-streams", str(max(16, 2 * a.fetchers))],
                               stdout=subprocess.DEVNULL, stderr=log)
        try:
            port = None
            for _ in range(500):
                m = re.search(r"port (\d+)", (tmp / "server.log").read_text())
                if m:
                    port = int(m.group(1))
                    break
                time.sleep(0.02)
            if port is None:
                raise SystemExit("gvx-brickstore did not start")
            addr = f"127.0.0.1:{port}"
            c = brickstore.connect(addr)
            print(f"machine: {platform.node()} {platform.platform()}, {os.cpu_count()} cores; "
                  f"{a.fetchers} fetchers, {a.batch} keys per call, {a.seconds:.0f} s per row, loopback")
            print(f"{'volume':<20} {'codec':<5} {'brick':>5} {'stored KB':>9} {'fetchers':>9} "
                  f"{'bricks/s':>9} {'MB/s':>8} {'decoded MB/s':>12}")
            for vid, codec, brick in vols:
                v = c.get_volume(vid)
                keys = [k for k in all_keys(v) if not (v.entries[v.index(*k)]["flags"] & 1)]
                stored = sum(int(v.entries[v.index(*k)]["stored_bytes"]) for k in keys) / len(keys)
                list(c.fetch_bricks(vid, keys[:4096]))  # page cache warm-up
                for kind in a.kinds.split(","):
                    bps, Bps = measure(addr, vid, keys, a.fetchers, kind, a.batch, a.seconds)
                    print(f"{vid:<20} {codec:<5} {brick:>5} {stored / 1024:>9.1f} {kind:>9} "
                          f"{bps:>9.0f} {Bps / 1e6:>8.0f} {bps * v.decoded_brick_bytes / 1e6:>12.0f}",
                          flush=True)
            c.close()
        finally:
            srv.terminate()
            srv.wait(timeout=10)


if __name__ == "__main__":
    main()
