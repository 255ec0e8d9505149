#!/usr/bin/env python3
"""Pre-filter benchmark: prints tables (Markdown), it is not a test.

(a) Large: generates a 2048^3 uint16 CT phantom with gvx-phantom (reused when present under
    --data), pre-filters it with gvx-prefilter for each codec and reports wall time, input
    MB/s, peak RSS of the pre-filter process and store size. Before each run the page cache
    is dropped (``sync; echo 3 > /proc/sys/vm/drop_caches``) when that is permitted; the
    table says which cache state each row had.
(b) Side by side on a 512^3 phantom, in the same run: gvx-prefilter against the same 2x mean
    pyramid built by tinybrain (``downsample_with_averaging``) and by ngff-zarr's dask path
    (``to_multiscales`` with ``Methods.DASK_BIN_SHRINK``, the dask block mean, written to a
    zarr store on disk). All three start from the raw file (warm page cache) and end with
    their pyramid on disk. The levels are compared voxel by voxel against gvx's.
(c) Brick size: gvx-prefilter on the 512^3 phantom with --brick 16, 32 and 64.

Needs the C++ build (``GVX_BUILD`` or --build) and, for (b), the packages in
bench/requirements.txt:  .venv/bin/python -m pip install -r bench/requirements.txt
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mdtable import table  # bench/mdtable.py, next to this script

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "client"))


def run_measured(cmd):
    """Runs cmd; returns (wall seconds, peak RSS bytes of that child, stderr text)."""
    t0 = time.perf_counter()
    p = subprocess.Popen([str(c) for c in cmd], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = p.stderr.read().decode(errors="replace")
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise RuntimeError(f"{cmd[0]} failed ({p.returncode}): {err.strip()}")
    return wall, usage.ru_maxrss * 1024, err


def drop_caches() -> bool:
    """Writes back dirty pages and drops the page cache; False when not permitted."""
    os.sync()
    try:
        with open("/proc/sys/vm/drop_caches", "w") as f:
            f.write("3\n")
        return True
    except OSError:
        return False


def phantom(build: Path, data: Path, n: int) -> tuple[Path, str]:
    raw = data / f"phantom_{n}.raw"
    want = n**3 * 2
    if raw.exists() and raw.stat().st_size == want and Path(str(raw) + ".json").exists():
        return raw, "reused"
    wall, rss, _ = run_measured(
        [build / "gvx-phantom", "--dims", f"{n},{n},{n}", "--dtype", "uint16", "-q", "-o", raw]
    )
    return raw, f"generated in {wall:.1f} s ({wall * 1e9 / n**3:.1f} ns/voxel, peak RSS {rss / 2**20:.0f} MiB)"


def prefilter(build, raw, out, codec="none", brick=32, extra=()):
    out.unlink(missing_ok=True)  # renaming over an old store would add its unlink to the time
    cmd = [build / "gvx-prefilter", raw, "-o", out, "--codec", codec, "--brick", str(brick), "--quiet", *extra]
    wall, rss, _ = run_measured(cmd)
    size = out.stat().st_size
    return wall, rss, size


def codecs_available(build, data):
    """Codecs this build has (a tiny pre-filter run per codec)."""
    tiny = data / "codec_probe.raw"
    np.zeros((4, 4, 4), np.uint16).tofile(tiny)
    Path(str(tiny) + ".json").write_text(json.dumps({"dims": [4, 4, 4], "dtype": "uint16"}))
    ok = []
    for c in ("none", "lz4", "zstd"):
        r = subprocess.run([build / "gvx-prefilter", tiny, "-o", data / "codec_probe.gvx", "--codec", c, "--quiet"],
                           capture_output=True)
        if r.returncode == 0:
            ok.append(c)
    for p in (tiny, Path(str(tiny) + ".json"), data / "codec_probe.gvx"):
        p.unlink(missing_ok=True)
    return ok


def part_large(args, build, data, codecs):
    n = args.size
    raw, how = phantom(build, data, n)
    in_bytes = n**3 * 2
    print(f"## (a) {n}^3 uint16 phantom ({in_bytes / 2**30:.0f} GiB), {how}\n")
    rows = []
    for codec in codecs:
        out = data / f"phantom_{n}_{codec}.gvx"
        dropped = drop_caches() if not args.warm else False
        cache = "cold (dropped)" if dropped else ("warm (--warm)" if args.warm else "not dropped (no permission)")
        load = os.getloadavg()[0]
        wall, rss, size = prefilter(build, raw, out, codec)
        rows.append([codec, cache, f"{load:.1f}", f"{wall:.1f}", f"{in_bytes / 1e6 / wall:.0f}", f"{rss / 2**30:.2f}",
                     f"{size / 2**30:.2f}", f"{size / in_bytes:.2f}",
                     "yes" if wall <= 120 and rss <= 4 * 2**30 else "no"])
        if not args.keep:
            out.unlink()
    table(["codec", "page cache", "load before", "wall s", "input MB/s", "peak RSS GiB", "store GiB", "store/raw",
           "<=120 s and <=4 GiB"], rows)
    if args.delete_raw:
        raw.unlink()
        Path(str(raw) + ".json").unlink()


def part_compare(args, build, data):
    try:
        import dask
        import ngff_zarr
        import tinybrain
        import zarr  # noqa: F401
    except ImportError as e:
        print(f"## (b) skipped: {e}. Install with:\n"
              f"    {sys.executable} -m pip install -r {ROOT / 'bench' / 'requirements.txt'}\n")
        return
    from importlib.metadata import version

    from gvx_client.store import Store

    n = args.small
    raw, how = phantom(build, data, n)
    in_bytes = n**3 * 2
    # gvx's pyramid for brick 32 stops at the level that is one brick: same count for all.
    levels = 1
    d = n
    while -(-d // 32) > 1:
        d = (d + 1) // 2
        levels += 1
    factors = [2**i for i in range(1, levels)]
    print(f"## (b) {n}^3 uint16 phantom ({how}): {levels} levels (1/1 .. 1/{factors[-1]}), "
          f"best of {args.repeat}, page cache warm for all\n")

    out = data / f"phantom_{n}.gvx"
    tb_dir = data / f"phantom_{n}_tinybrain"
    zarr_dir = data / f"phantom_{n}.ome.zarr"

    def run_gvx():
        return prefilter(build, raw, out, "none")[:2]  # wall, peak RSS

    def run_tinybrain():
        if tb_dir.exists():
            shutil.rmtree(tb_dir)
        tb_dir.mkdir()
        t0 = time.perf_counter()
        vol = np.fromfile(raw, dtype=np.uint16).reshape(n, n, n).transpose(2, 1, 0)  # x, y, z view
        mips = tinybrain.downsample_with_averaging(vol, (2, 2, 2), num_mips=levels - 1)
        for i, m in enumerate(mips):
            np.ascontiguousarray(m).tofile(tb_dir / f"level{i + 1}.raw")
        return time.perf_counter() - t0, None

    def run_ngff():
        if zarr_dir.exists():
            shutil.rmtree(zarr_dir)
        t0 = time.perf_counter()
        vol = np.fromfile(raw, dtype=np.uint16).reshape(n, n, n)
        img = ngff_zarr.to_ngff_image(vol, dims=["z", "y", "x"])
        ms = ngff_zarr.to_multiscales(img, scale_factors=factors, method=ngff_zarr.Methods.DASK_BIN_SHRINK,
                                      chunks=64)
        ngff_zarr.to_ngff_zarr(str(zarr_dir), ms, overwrite=True)
        return time.perf_counter() - t0, None

    tools = [("gvx-prefilter (C++, --codec none)", run_gvx),
             (f"tinybrain {version('tinybrain')} downsample_with_averaging -> raw files", run_tinybrain),
             (f"ngff-zarr {ngff_zarr.__version__} + dask {dask.__version__} (DASK_BIN_SHRINK -> zarr)", run_ngff)]
    results = []
    for name, fn in tools:
        best = None
        for _ in range(args.repeat):
            w, rss = fn()
            best = w if best is None else min(best, w)
        results.append((name, best, rss))
    gvx_t = results[0][1]
    ngff_t = results[2][1]
    rows = []
    for name, t, rss in results:
        rows.append([name, f"{t:.2f}", f"{in_bytes / 1e6 / t:.0f}", f"{t / gvx_t:.1f}x"])
    table(["tool", "wall s", "input MB/s", "time / gvx"], rows)
    print(f"gvx-prefilter throughput / ngff-zarr dask path: {ngff_t / gvx_t:.1f}x "
          f"(target >= 10x: {'met' if ngff_t / gvx_t >= 10 else 'NOT met'})\n")

    # Same pyramid? Level 1 and the last level, voxel by voxel.
    s = Store(str(out))
    ms = ngff_zarr.from_ngff_zarr(str(zarr_dir))
    checks = []
    for lv in (1, levels - 1):
        g = s.level_array(lv)  # z, y, x
        z = np.asarray(ms.images[lv].data)
        tb = np.fromfile(tb_dir / f"level{lv}.raw", dtype=np.uint16).reshape(g.shape[::-1]).transpose(2, 1, 0)
        checks.append([lv, "x".join(map(str, g.shape[::-1])),
                       int(np.abs(g.astype(np.int32) - z.astype(np.int32)).max()),
                       int(np.abs(g.astype(np.int32) - tb.astype(np.int32)).max())])
    table(["level", "dims", "max |gvx - ngff-zarr|", "max |gvx - tinybrain|"], checks)
    if not args.keep:
        out.unlink()
        shutil.rmtree(tb_dir)
        shutil.rmtree(zarr_dir)


def part_bricks(args, build, data, codecs):
    n = args.small
    raw, _ = phantom(build, data, n)
    in_bytes = n**3 * 2
    print(f"## (c) brick size on the {n}^3 uint16 phantom (page cache warm, best of {args.repeat})\n")
    rows = []
    for brick in (16, 32, 64):
        for codec in [c for c in codecs if c in ("none", "lz4")]:
            out = data / f"phantom_{n}_b{brick}_{codec}.gvx"
            best = None
            for _ in range(args.repeat):
                wall, rss, size = prefilter(build, raw, out, codec, brick)
                best = wall if best is None else min(best, wall)
            meta = json.loads(subprocess.run([build / "gvx-inspect", out, "--json"], capture_output=True,
                                             text=True, check=True).stdout)
            bc = meta["brick_counts"]
            s = brick + 2
            rows.append([brick, codec, f"{best:.2f}", f"{in_bytes / 1e6 / best:.0f}", bc["total"], bc["constant"],
                         f"{size / 2**20:.0f}", f"{size / in_bytes:.2f}", f"{s**3 / brick**3:.2f}"])
            out.unlink()
    table(["brick", "codec", "wall s", "input MB/s", "bricks", "constant", "store MiB", "store/raw",
           "apron overhead"], rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT / "data" / "bench"), help="folder for phantoms and stores")
    ap.add_argument("--build", default=os.environ.get("GVX_BUILD", str(ROOT / "build")))
    ap.add_argument("--size", type=int, default=2048, help="edge of the large phantom")
    ap.add_argument("--small", type=int, default=512, help="edge of the comparison phantom")
    ap.add_argument("--codecs", default="none,lz4,zstd")
    ap.add_argument("--repeat", type=int, default=2, help="runs per tool in (b) and (c); best is shown")
    ap.add_argument("--warm", action="store_true", help="do not drop the page cache in (a)")
    ap.add_argument("--skip", default="", help="comma list of parts to skip: a,b,c")
    ap.add_argument("--keep", action="store_true", help="keep the stores written")
    ap.add_argument("--delete-raw", action="store_true", help="delete the large phantom afterwards")
    args = ap.parse_args()
    sys.stdout.reconfigure(line_buffering=True)  # rows appear as they are measured
    build = Path(args.build)
    data = Path(args.data)
    data.mkdir(parents=True, exist_ok=True)
    for t in ("gvx-phantom", "gvx-prefilter", "gvx-inspect"):
        if not (build / t).exists():
            sys.exit(f"{build / t} not found: build first (cmake --build BUILD) or pass --build")
    codecs = [c for c in codecs_available(build, data) if c in args.codecs.split(",")]
    skip = set(args.skip.split(","))
    print(f"# GVX pre-filter benchmark, {datetime.datetime.now().isoformat(timespec='minutes')}\n")
    print(f"machine: {platform.node()}, {platform.platform()}, {os.cpu_count()} CPUs, "
          f"{os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2**30:.0f} GiB RAM; build {build}; "
          f"codecs {', '.join(codecs)}; 1-min load average at start "
          f"{os.getloadavg()[0]:.1f} (other processes share these cores)\n")
    if "a" not in skip:
        part_large(args, build, data, codecs)
    if "b" not in skip:
        part_compare(args, build, data)
    if "c" not in skip:
        part_bricks(args, build, data, codecs)


if __name__ == "__main__":
    main()
