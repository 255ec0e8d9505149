#!/usr/bin/env python3
"""GVX's CPU back end against VTK's CPU ray caster: prints a table (Markdown), it is not a test.

Both render the same volume with the same image size, camera, sample distance, transfer
function and shading:

* volume: a 512^3 uint16 CT phantom from gvx-phantom (stored = HU + 1024), pre-filtered with
  gvx-prefilter for GVX; VTK gets the raw file (numpy.fromfile) as vtkImageData with the
  sidecar's spacing and origin (direction is identity for the phantom);
* image: 1024x768 (--size);
* camera: GVX's named "anterior" view (server/core/camera.cc NamedView): centre of the voxel
  box [-0.5, n - 0.5], eye at centre - (0, dist, 0), dist = radius / sin(fov / 2) * 1.05, up +z,
  vertical fov 30 degrees (VTK's view angle is vertical too);
* sample distance: GVX's DVR step, 0.5 x the smallest spacing (level 0); VTK's
  SampleDistance and InteractiveSampleDistance set to it, AutoAdjustSampleDistances off,
  LockSampleDistanceToInputSpacing off, image sample distance 1;
* transfer function: GVX's ct-bone preset (server/core/transfer_function.cc) converted from HU
  to stored values; GVX's opacity is per millimetre with opacity correction
  1 - (1 - a)^(step / 1 mm), so VTK's ScalarOpacityUnitDistance is 1 mm (its default);
* shading: Blinn-Phong headlight, ambient 0.25, diffuse 0.65, specular 0.35, power 32.

What is timed:

* GVX (gvx-snap --device cpu --stats, one fresh process per run):
  - "first full image": time to the converged image from a cold start: wall time of the
    whole gvx-snap process (open the store, all frames until one has no misses, write the PNG)
    with the store evicted from the page cache first (posix_fadvise DONTNEED on that file only,
    so other users of the machine keep their cache); gvx-snap's own "seconds" (the frame loop
    only) is shown beside it;
  - "repeated frame": the converged view rendered --repeats more times in the same process
    (gvx-snap --repeat, all bricks resident, no misses), the median of each process, then the
    median over the warm runs; the first converged frame (last_render_ms) is shown beside it.
* VTK (vtkFixedPointVolumeRayCastMapper, off-screen EGL window, in this process):
  - reading the raw file into vtkImageData and creating the GL context (one empty Render)
    are setup and not timed in the table (shown beside it);
  - "first full image": the first RenderWindow.Render() with the volume; it includes the
    mapper's one-off work (gradient estimation and normal encoding for shading, the min/max
    volume for space leaping, the transfer-function tables), which the mapper does not let
    one do apart from a render;
  - "repeated frame": median of --vtk-repeats further Render() calls (camera marked
    modified each time; the mapper re-casts every ray, its own GetTimeToDraw agrees), taken
    in blocks between the GVX processes so that both see the same machine load.

Diagnostic rows (not the target comparison): shading off on both sides, and a smaller image
(--small). At 512x384 GVX's pixel footprint would choose level 1 (twice the step), so that row
passes --quality 3 to keep GVX at level 0 with the same sample distance as VTK.

The machine may be shared: for every measurement the CPU time other processes used during it
is shown ("other load", in cores, from /proc/stat minus this measurement's own CPU time).

Saves gvx.png, vtk.png (and a side-by-side PNG, --side-by-side) and prints a comparison of
their non-black extents as a sanity check of the setup.

Needs the C++ build (--build or GVX_BUILD) and the vtk wheel (bench/requirements.txt), e.g.
  python3 -m venv build-vtkbench/venv && build-vtkbench/venv/bin/pip install -r bench/requirements.txt
  build-vtkbench/venv/bin/python bench/cpu_vs_vtk.py
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mdtable import table  # bench/mdtable.py, next to this script

ROOT = Path(__file__).resolve().parents[1]

# GVX's ct-bone preset (server/core/transfer_function.cc): HU, r, g, b, opacity per mm.
CT_BONE = [
    (150, 0.8, 0.5, 0.4, 0.0),
    (250, 0.9, 0.7, 0.55, 0.08),
    (500, 0.95, 0.9, 0.8, 0.35),
    (1000, 1.0, 0.98, 0.92, 0.7),
    (2000, 1.0, 1.0, 1.0, 0.85),
]
AMBIENT, DIFFUSE, SPECULAR, SPECULAR_POWER = 0.25, 0.65, 0.35, 32.0
FOV_DEG = 30.0


# ---------------------------------------------------------------------------------------------
# Load measurement


def _busy_jiffies() -> int:
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    idle = v[3] + (v[4] if len(v) > 4 else 0)  # idle + iowait
    return sum(v[:8]) - idle


class OtherLoad:
    """CPU time (cores) that processes other than the measured one used during an interval."""

    def __init__(self):
        self.hz = os.sysconf("SC_CLK_TCK")

    def start(self):
        self.j0, self.t0 = _busy_jiffies(), time.perf_counter()

    def stop(self, own_cpu_s: float) -> float:
        busy = (_busy_jiffies() - self.j0) / self.hz
        wall = time.perf_counter() - self.t0
        return max(0.0, (busy - own_cpu_s) / wall) if wall > 0 else 0.0


# ---------------------------------------------------------------------------------------------
# Data


def run_checked(cmd):
    p = subprocess.run([str(c) for c in cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{cmd[0]} failed ({p.returncode}): {p.stderr.strip()}")
    return p.stdout


def ensure_volume(build: Path, data: Path, n: int) -> tuple[Path, Path, dict]:
    raw = data / f"ct{n}.raw"
    gvx = data / f"ct{n}.gvx"
    if not (raw.exists() and raw.stat().st_size == n**3 * 2 and Path(str(raw) + ".json").exists()):
        run_checked([build / "gvx-phantom", "--dims", f"{n},{n},{n}", "--dtype", "uint16", "-q", "-o", raw])
        gvx.unlink(missing_ok=True)
    if not gvx.exists() or gvx.stat().st_mtime < raw.stat().st_mtime:
        run_checked([build / "gvx-prefilter", raw, "-o", gvx, "--quiet"])
    meta = json.loads(Path(str(raw) + ".json").read_text())
    return raw, gvx, meta


def evict(path: Path) -> None:
    """Drops one file's pages from the page cache (only that file)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def resident_fraction(path: Path) -> float | None:
    """Fraction of the file in the page cache (util-linux fincore), None when unknown."""
    try:
        out = subprocess.run(["fincore", "-b", "-n", "-o", "RES,SIZE", str(path)], capture_output=True,
                             text=True, check=True).stdout.split()
        return int(out[0]) / max(1, int(out[1]))
    except (OSError, subprocess.CalledProcessError, ValueError, IndexError):
        return None


def geometry(meta: dict):
    """GVX's anterior view of the volume: centre, eye, up (world = LPS mm), smallest spacing."""
    dims, sp, org = meta["dims"], meta["spacing"], meta["origin"]
    direction = meta.get("direction", [1, 0, 0, 0, 1, 0, 0, 0, 1])
    if [float(x) for x in direction] != [1, 0, 0, 0, 1, 0, 0, 0, 1]:
        sys.exit("this benchmark handles identity direction cosines only (vtkImageData has none)")
    lo = [o - 0.5 * s for o, s in zip(org, sp)]
    hi = [o + (n - 0.5) * s for o, n, s in zip(org, dims, sp)]
    centre = [0.5 * (a + b) for a, b in zip(lo, hi)]
    radius = math.sqrt(sum(0.25 * (b - a) ** 2 for a, b in zip(lo, hi)))
    dist = radius / math.sin(math.radians(FOV_DEG / 2)) * 1.05
    eye = [centre[0], centre[1] - dist, centre[2]]
    return centre, eye, [0.0, 0.0, 1.0], min(sp)


# ---------------------------------------------------------------------------------------------
# GVX


def run_gvx(build: Path, store: Path, size: str, png: Path, extra=(), cold=False, repeats=0) -> dict:
    """One gvx-snap process; its stats JSON plus wall time, its own CPU time (rusage) and load."""
    if cold:
        evict(store)
    res = resident_fraction(store)
    cmd = [build / "gvx-snap", store, "-o", png, "--device", "cpu", "--size", size, "--view", "anterior",
           "--mode", "dvr", "--preset", "ct-bone", "--stats", "--repeat", str(repeats), *extra]
    load = OtherLoad()
    load.start()
    t0 = time.perf_counter()
    p = subprocess.Popen([str(c) for c in cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out = p.stdout.read()
    err = p.stderr.read()
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise RuntimeError(f"gvx-snap failed ({p.returncode}): {err.decode(errors='replace').strip()}")
    st = json.loads(out.decode().strip().splitlines()[-1])
    cpu = ru.ru_utime + ru.ru_stime
    st.update(wall=wall, cpu=cpu, other=load.stop(cpu), resident_before=res)
    return st


# ---------------------------------------------------------------------------------------------
# VTK


class VtkSide:
    def __init__(self, raw: Path, meta: dict, width: int, height: int):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
        import vtk  # noqa: F401  (the PyPI wheel)
        from vtk.util import numpy_support

        self.vtk = vtk
        t0 = time.perf_counter()
        nx, ny, nz = meta["dims"]
        self.voxels = np.fromfile(raw, dtype="<u2")  # x fastest: vtkImageData's point order
        assert self.voxels.size == nx * ny * nz
        img = vtk.vtkImageData()
        img.SetDimensions(nx, ny, nz)
        img.SetSpacing(*meta["spacing"])
        img.SetOrigin(*meta["origin"])  # voxel centre of index 0, as GVX's patient matrix
        self.scalars = numpy_support.numpy_to_vtk(self.voxels, deep=0, array_type=vtk.VTK_UNSIGNED_SHORT)
        img.GetPointData().SetScalars(self.scalars)
        self.read_s = time.perf_counter() - t0

        slope = meta["rescale"]["slope"]
        intercept = meta["rescale"]["intercept"]
        ctf = vtk.vtkColorTransferFunction()
        otf = vtk.vtkPiecewiseFunction()
        for hu, r, g, b, a in CT_BONE:
            s = (hu - intercept) / slope
            ctf.AddRGBPoint(s, r, g, b)
            otf.AddPoint(s, a)
        centre, eye, up, min_spacing = geometry(meta)
        self.step = 0.5 * min_spacing
        prop = vtk.vtkVolumeProperty()
        prop.SetColor(ctf)
        prop.SetScalarOpacity(otf)
        prop.SetScalarOpacityUnitDistance(1.0)  # mm, as GVX's opacity
        prop.SetInterpolationTypeToLinear()
        prop.ShadeOn()
        prop.SetAmbient(AMBIENT)
        prop.SetDiffuse(DIFFUSE)
        prop.SetSpecular(SPECULAR)
        prop.SetSpecularPower(SPECULAR_POWER)
        self.prop = prop

        m = vtk.vtkFixedPointVolumeRayCastMapper()
        m.SetInputData(img)
        m.SetAutoAdjustSampleDistances(0)
        m.SetLockSampleDistanceToInputSpacing(0)
        m.SetSampleDistance(self.step)
        m.SetInteractiveSampleDistance(self.step)
        m.SetImageSampleDistance(1.0)
        m.SetMinimumImageSampleDistance(1.0)
        m.SetMaximumImageSampleDistance(1.0)
        self.mapper = m
        vol = vtk.vtkVolume()
        vol.SetMapper(m)
        vol.SetProperty(prop)
        self.volume = vol

        t0 = time.perf_counter()
        ren = vtk.vtkRenderer()
        ren.SetBackground(0, 0, 0)
        win = vtk.vtkRenderWindow()
        win.SetOffScreenRendering(1)
        win.SetMultiSamples(0)
        win.SetSize(width, height)
        win.AddRenderer(ren)
        win.Render()  # creates the GL context: setup, not timed below
        self.context_s = time.perf_counter() - t0
        self.window_class = win.GetClassName()
        ren.AddVolume(vol)
        cam = ren.GetActiveCamera()
        cam.SetFocalPoint(*centre)
        cam.SetPosition(*eye)
        cam.SetViewUp(*up)
        cam.SetViewAngle(FOV_DEG)
        ren.ResetCameraClippingRange()
        self.ren, self.win, self.cam = ren, win, cam

    def set_size(self, width, height):
        self.win.SetSize(width, height)

    def set_shading(self, on: bool):
        self.prop.SetShade(1 if on else 0)

    def render(self) -> dict:
        self.cam.Modified()
        load = OtherLoad()
        load.start()
        c0 = time.process_time()
        t0 = time.perf_counter()
        self.win.Render()
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        return dict(wall=wall, cpu=cpu, mapper=self.mapper.GetTimeToDraw(), other=load.stop(cpu))

    def save(self, png: Path):
        vtk = self.vtk
        w2i = vtk.vtkWindowToImageFilter()
        w2i.SetInput(self.win)
        w2i.ReadFrontBufferOff()
        w2i.Update()
        wr = vtk.vtkPNGWriter()
        wr.SetFileName(str(png))
        wr.SetInputConnection(w2i.GetOutputPort())
        wr.Write()


# ---------------------------------------------------------------------------------------------
# Images


def compare_images(a_png: Path, b_png: Path, side_by_side: Path | None, labels=("GVX CPU", "VTK")):
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        print("(Pillow missing: no image comparison)\n")
        return
    ims = [Image.open(p).convert("RGB") for p in (a_png, b_png)]
    arrs = [np.asarray(im, dtype=np.float32) for im in ims]
    print("Sanity check of the setup (pixels brighter than 8/255 in any channel):\n")
    boxes = []
    for name, a in zip(labels, arrs):
        mask = a.max(axis=2) > 8
        ys, xs = np.nonzero(mask)
        box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1) if xs.size else (0, 0, 1, 1)
        boxes.append(box)
        cx, cy = (xs.mean(), ys.mean()) if xs.size else (float("nan"),) * 2
        print(f"- {name}: extent x {box[0]}..{box[2]}, y {box[1]}..{box[3]}, centroid ({cx:.0f}, {cy:.0f}), "
              f"coverage {mask.mean() * 100:.1f}%, mean RGB {a[mask].mean(axis=0).round(0).tolist() if xs.size else '-'}")
    both = (arrs[0].max(axis=2) > 8) & (arrs[1].max(axis=2) > 8)
    either = (arrs[0].max(axis=2) > 8) | (arrs[1].max(axis=2) > 8)
    print(f"- overlap of the two masks (intersection / union): {both.sum() / max(1, either.sum()):.3f}; "
          f"mean |difference| {np.abs(arrs[0] - arrs[1]).mean():.1f} / 255 over the image\n")
    if side_by_side is None:
        return
    x0 = max(0, min(b[0] for b in boxes) - 16)
    y0 = max(0, min(b[1] for b in boxes) - 16)
    x1 = min(ims[0].width, max(b[2] for b in boxes) + 16)
    y1 = min(ims[0].height, max(b[3] for b in boxes) + 16)
    crops = [im.crop((x0, y0, x1, y1)) for im in ims]
    scale = min(1.0, 360 / crops[0].height)
    crops = [c.resize((round(c.width * scale), round(c.height * scale)), Image.LANCZOS) for c in crops]
    w, h = crops[0].size
    out = Image.new("RGB", (2 * w + 8, h + 22), (0, 0, 0))
    draw = ImageDraw.Draw(out)
    for i, (c, lab) in enumerate(zip(crops, labels)):
        out.paste(c, (i * (w + 8), 22))
        draw.text((i * (w + 8) + 6, 5), lab, fill=(255, 255, 255))
    side_by_side.parent.mkdir(parents=True, exist_ok=True)
    out.quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(side_by_side, optimize=True)
    print(f"side by side: {side_by_side} ({side_by_side.stat().st_size / 1024:.0f} KiB, crop "
          f"x {x0}..{x1}, y {y0}..{y1} of the {ims[0].width}x{ims[0].height} frames)\n")


# ---------------------------------------------------------------------------------------------


def machine_line(build: Path) -> str:
    model = "?"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    osname = platform.platform()
    try:
        for line in open("/etc/os-release"):
            if line.startswith("PRETTY_NAME="):
                osname = line.split("=", 1)[1].strip().strip('"')
    except OSError:
        pass
    ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return (f"{osname}, {os.cpu_count()} CPUs ({model}), {ram:.0f} GiB RAM; build {build}; "
            f"1-min load average at start {os.getloadavg()[0]:.1f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--build", default=os.environ.get("GVX_BUILD", str(ROOT / "build")))
    ap.add_argument("--data", default=str(ROOT / "data" / "vtkbench"), help="folder for the phantom and store")
    ap.add_argument("--n", type=int, default=512, help="edge of the phantom")
    ap.add_argument("--size", default="1024x768")
    ap.add_argument("--small", default="512x384", help="diagnostic smaller image ('' to skip)")
    ap.add_argument("--small-quality", default="3", help="gvx-snap --quality for the small image (keeps level 0)")
    ap.add_argument("--gvx-runs", type=int, default=4, help="gvx-snap runs (the first cold)")
    ap.add_argument("--vtk-repeats", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=5, help="gvx-snap --repeat: warm frames per GVX run")
    ap.add_argument("--no-extra", action="store_true", help="skip the shading-off and small-image rows")
    ap.add_argument("--images", default=str(ROOT / "out" / "cpu_vs_vtk"), help="folder for gvx.png, vtk.png")
    ap.add_argument("--side-by-side", default="", help="also write a small side-by-side PNG here")
    args = ap.parse_args()
    sys.stdout.reconfigure(line_buffering=True)
    build = Path(args.build)
    for t in ("gvx-phantom", "gvx-prefilter", "gvx-snap"):
        if not (build / t).exists():
            sys.exit(f"{build / t} not found: build first or pass --build")
    try:
        import vtk
    except ImportError:
        sys.exit("the vtk wheel is missing: pip install -r bench/requirements.txt (in its own venv)")
    data = Path(args.data)
    data.mkdir(parents=True, exist_ok=True)
    images = Path(args.images)
    images.mkdir(parents=True, exist_ok=True)
    W, H = (int(x) for x in args.size.split("x"))

    print(f"# GVX CPU back end vs VTK CPU ray caster, {datetime.datetime.now().isoformat(timespec='minutes')}\n")
    print(f"machine: {machine_line(build)}; VTK {vtk.vtkVersion.GetVTKVersion()} (PyPI wheel), "
          f"numpy {np.__version__}, Python {platform.python_version()}\n")
    raw, store, meta = ensure_volume(build, data, args.n)
    centre, eye, up, min_spacing = geometry(meta)
    print(f"volume: {raw.name} {meta['dims']} uint16, spacing {meta['spacing'][0]:.4f} mm; store {store.name} "
          f"({store.stat().st_size / 1e6:.0f} MB); image {args.size}; anterior view, eye "
          f"({eye[0]:.1f}, {eye[1]:.1f}, {eye[2]:.1f}) -> centre ({centre[0]:.1f}, {centre[1]:.1f}, "
          f"{centre[2]:.1f}), up +z, fov {FOV_DEG:.0f} deg; sample distance {0.5 * min_spacing:.4f} mm; "
          f"ct-bone, opacity unit 1 mm; shading a/d/s/p {AMBIENT}/{DIFFUSE}/{SPECULAR}/"
          f"{SPECULAR_POWER:.0f}\n")

    gvx_png, vtk_png = images / "gvx.png", images / "vtk.png"
    # GVX: cold first, then warm runs; VTK in between so that both see similar machine load.
    # The cold run times the first full image (process wall), so it renders no repeats.
    gvx_runs = [run_gvx(build, store, args.size, gvx_png, cold=True)]
    vs = VtkSide(raw, meta, W, H)
    vtk_first = vs.render()
    vtk_rep = []
    warm = max(1, args.gvx_runs - 1)
    for i in range(warm):
        block = args.vtk_repeats // warm + (1 if i < args.vtk_repeats % warm else 0)
        vtk_rep += [vs.render() for _ in range(block)]
        gvx_runs.append(run_gvx(build, store, args.size, gvx_png, repeats=args.repeats))
    vs.save(vtk_png)

    print("Runs (wall s; cpu s = CPU time of the measured process; other = cores used by other "
          "processes meanwhile):\n")
    rows = []
    for i, r in enumerate(gvx_runs):
        res = r["resident_before"]
        rows.append([f"gvx-snap run {i + 1}" + (" (cold: store evicted)" if i == 0 else " (warm page cache)"),
                     f"{r['wall']:.2f}", f"{r['seconds']:.2f}", r["frames"], f"{r['last_render_ms'] / 1e3:.3f}",
                     f"{r['repeat_render_ms'] / 1e3:.3f}" if r.get("repeats") else "-",
                     f"{r['cpu']:.1f}", f"{r['other']:.2f}",
                     "?" if res is None else f"{res * 100:.0f}%"])
    table(["GVX", "process wall s", "frame loop s", "frames", "first converged frame s",
           f"repeated frame s (median of {args.repeats})", "cpu s", "other", "store cached before"], rows)
    rows = [["first Render()", f"{vtk_first['wall']:.3f}", f"{vtk_first['mapper']:.3f}", f"{vtk_first['cpu']:.2f}",
             f"{vtk_first['other']:.2f}"]]
    for i, r in enumerate(vtk_rep):
        rows.append([f"repeat {i + 1}", f"{r['wall']:.3f}", f"{r['mapper']:.3f}", f"{r['cpu']:.2f}", f"{r['other']:.2f}"])
    print(f"VTK setup, not in the table below: raw read + vtkImageData {vs.read_s:.2f} s, "
          f"GL context ({vs.window_class}) {vs.context_s:.2f} s\n")
    table(["VTK", "wall s", "mapper GetTimeToDraw s", "cpu s", "other"], rows)

    gvx_first = gvx_runs[0]["wall"]
    warm_runs = gvx_runs[1:]
    gvx_frame = statistics.median(r["repeat_render_ms"] / 1e3 for r in warm_runs)
    vtk_frame = statistics.median(r["wall"] for r in vtk_rep)
    main_rows = [
        [f"GVX CPU back end (gvx-snap --device cpu), {args.size}",
         f"{gvx_first:.2f} (cold process, {gvx_runs[0]['frames']} frames to converged)",
         f"{gvx_frame:.3f} (median of {len(warm_runs)} runs x {args.repeats})", f"{gvx_first / vtk_first['wall']:.2f}",
         f"{gvx_frame / vtk_frame:.2f}"],
        [f"VTK {vtk.vtkVersion.GetVTKVersion()} vtkFixedPointVolumeRayCastMapper, {args.size}",
         f"{vtk_first['wall']:.2f} (first Render(), incl. gradients)",
         f"{vtk_frame:.3f} (median of {len(vtk_rep)})", "1", "1"],
    ]

    extra_rows = []
    if not args.no_extra:
        # Shading off, same size.
        vs.set_shading(False)
        vs.render()  # the first unshaded render may rebuild tables
        v_ns = statistics.median(vs.render()["wall"] for _ in range(3))
        g_ns = run_gvx(build, store, args.size, images / "gvx_noshade.png", extra=["--no-shading"], repeats=args.repeats)
        extra_rows.append([f"shading off, {args.size}", f"{g_ns['repeat_render_ms'] / 1e3:.3f}", f"{v_ns:.3f}",
                           f"{g_ns['repeat_render_ms'] / 1e3 / v_ns:.2f}"])
        vs.set_shading(True)
        if args.small:
            w, h = (int(x) for x in args.small.split("x"))
            vs.set_size(w, h)
            vs.render()
            v_sm = statistics.median(vs.render()["wall"] for _ in range(3))
            g_sm = run_gvx(build, store, args.small, images / "gvx_small.png",
                                 extra=["--quality", args.small_quality], repeats=args.repeats)
            extra_rows.append([f"shading on, {args.small} (gvx --quality {args.small_quality}: level 0)",
                               f"{g_sm['repeat_render_ms'] / 1e3:.3f}", f"{v_sm:.3f}",
                               f"{g_sm['repeat_render_ms'] / 1e3 / v_sm:.2f}"])

    print(f"## Result: {args.n}^3 uint16 CT phantom, {args.size}, DVR ct-bone, shading on\n")
    table(["method", "first full image s", "repeated frame s (median)", "ratio GVX/VTK first",
           "ratio GVX/VTK repeated"], main_rows)
    ratio = gvx_frame / vtk_frame
    verdict = "met" if ratio <= 0.2 else "NOT met"
    speed = f"GVX is {1 / ratio:.2f}x faster" if ratio < 1 else f"GVX is {ratio:.2f}x slower"
    print(f"Target (GVX CPU >= 5x faster than VTK's CPU ray caster, repeated frames, i.e. ratio <= 0.20): "
          f"{verdict}; {speed} than VTK per frame"
          + ("" if ratio <= 0.2 else f", {ratio / 0.2:.1f}x short of the target") + ".\n")
    if extra_rows:
        print("Diagnostic rows (repeated/converged frame, s):\n")
        table(["case", "GVX", "VTK", "ratio GVX/VTK"], extra_rows)

    compare_images(gvx_png, vtk_png, Path(args.side_by_side) if args.side_by_side else None)
    print(f"images: {gvx_png}, {vtk_png}")


if __name__ == "__main__":
    main()
