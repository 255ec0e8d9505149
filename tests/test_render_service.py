"""The render node end to end: real gvx-brickstore and gvx-render (--device cpu) processes on
loopback ports, serving small phantom stores made by gvx-phantom + gvx-prefilter, driven by
``gvx_client.render``. Converged frames are checked against images computed another way: the
render core's double-precision brute-force reference (``gvx-snap --reference``, PSNR) and the
same core run without any service (``gvx-snap --device cpu``, RMS within 1/255). Also: the
JPEG-then-PNG sequence and reduced size while moving, latest wins, a brick store killed and
restarted mid-stream, a store replaced between the two calls of a volume's open (through a
forwarding proxy), two sessions on two volumes at once, TLS + bearer token (accepted and
refused), the start-up security policy, bad requests, limits and client disconnects. Every
process is killed at the end of its test; every wait is bounded."""

import io
import json
import os
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import types
import urllib.parse
from pathlib import Path

import grpc
import numpy as np
import pytest
from PIL import Image

from conftest import ROOT, Proc, phantom_store, psnr, run, self_signed, store_geometry, tool
from gvx_client import brickstore, render
from gvx_client._proto import brickstore_pb2_grpc, render_pb2_grpc
from gvx_client._proto import render_pb2 as pb

TOKEN = "render-t0ken-0123456789abcdef"
SIZE = (128, 128)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def procs(tmp_path):
    started = []

    def brickstore(root, port=0, *args, expect_start=True):
        p = Proc([tool("gvx-brickstore"), "--root", root, "--listen", f"127.0.0.1:{port}", *args],
                 tmp_path / f"bs-{len(started)}.log", expect_start=expect_start)
        started.append(p)
        return p

    def node(bs_addr, *args, expect_start=True):
        argv = [tool("gvx-render"), "--brickstore", bs_addr, "--device", "cpu"]
        if not any(str(a) == "--listen" for a in args):
            argv += ["--listen", "127.0.0.1:0"]
        p = Proc(argv + list(args), tmp_path / f"rn-{len(started)}.log", expect_start=expect_start)
        started.append(p)
        return p

    yield brickstore, node
    for p in started:
        p.stop()


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    work = tmp_path_factory.mktemp("render")
    root = work / "root"
    root.mkdir()
    for name, dims, codec, seed in [("ct_a", (64, 64, 64), "zstd", 1),
                                    ("ct_b", (64, 48, 40), "lz4", 2),
                                    ("ct_c", (64, 64, 64), "none", 3)]:
        shutil.copy(phantom_store(work, name, dims, codec, seed=seed), root / f"{name}.gvx")
    return root


def snap(stores, vid, out, *args):
    """gvx-snap of the same store: the render core without any service."""
    run([tool("gvx-snap"), stores / f"{vid}.gvx", "-o", out, *args])
    return np.asarray(Image.open(out).convert("RGB")).astype(np.float64)


def rgb(a):
    return np.asarray(a)[:, :, :3].astype(np.float64)


def rms(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


def assert_serves_the_three_volumes(c):
    """c lists ct_a..ct_c, streams a session of ct_b to convergence and renders ct_a; closes c."""
    assert [v.volume_id for v in c.list_volumes()] == ["ct_a", "ct_b", "ct_c"]
    with c.open_session("ct_b") as s:
        s.set_view(size=(64, 64))
        assert stream_until_converged(s)[-1].rgba.shape == (64, 64, 4)
    rgba, _ = c.render_image("ct_a", size=(32, 32))
    assert rgba.shape == (32, 32, 4)
    c.close()


def stream_until_converged(session, timeout=30):
    frames = []
    deadline = time.monotonic() + timeout
    for f in session.frames(timeout=timeout):
        frames.append(f)
        if f.converged or time.monotonic() > deadline:
            break
    assert frames and frames[-1].converged, "no converged frame"
    return frames


@pytest.fixture
def node(stores, procs):
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr)
    rc = render.connect(rn.addr, timeout=30)
    yield bs, rn, rc
    rc.close()


def test_list_volumes(node, stores):
    bs, rn, rc = node
    vols = rc.list_volumes()
    assert [v.volume_id for v in vols] == ["ct_a", "ct_b", "ct_c"]
    assert [v.modality for v in vols] == ["CT"] * 3
    assert rc.health() == "SERVING"
    assert rc.health("gvx.render.v1.Render") == "SERVING"


def test_stream_converges_and_matches_core(node, stores, tmp_path):
    bs, rn, rc = node
    with rc.open_session("ct_a") as s:
        assert s.info.volume.volume_id == "ct_a" and list(s.info.volume.dims) == [64, 64, 64]
        assert s.info.volume.modality == "CT"
        assert "ct-bone" in s.info.presets and len(s.info.patient_matrix) == 16
        seq = s.set_view(size=SIZE, view="anterior", quality=2.0)
        frames = stream_until_converged(s)
    last = frames[-1]
    # JPEG at half size while moving (CPU node), then exactly one lossless PNG at full size.
    assert frames[0].encoding == pb.IMAGE_ENCODING_JPEG and not frames[0].converged
    assert frames[0].rgba.shape[:2] == (SIZE[1] // 2, SIZE[0] // 2)
    assert frames[0].view_size == SIZE
    assert last.encoding == pb.IMAGE_ENCODING_PNG and last.rgba.shape == (SIZE[1], SIZE[0], 4)
    assert sum(f.converged for f in frames) == 1
    assert all(f.sequence == seq for f in frames)
    assert [f.number for f in frames] == sorted({f.number for f in frames})
    assert last.stats.misses == 0 and last.stats.brickstore_connected
    assert 0 < last.stats.cache_fill <= 1
    assert sum(f.stats.bytes_fetched for f in frames) > 0  # cold cache: bricks came over gRPC
    core = snap(stores, "ct_a", tmp_path / "core.png", "--size", "128x128", "--device", "cpu",
                "--quality", "2")
    assert rms(rgb(last.rgba), core) <= 1.0
    ref = snap(stores, "ct_a", tmp_path / "ref.png", "--size", "128x128", "--reference")
    assert psnr(rgb(last.rgba), ref) >= 40.0
    assert core.mean() > 5  # not an empty picture


SNAP_CASES = [
    ["--view", "anterior"],
    ["--view", "left", "--mode", "mip", "--window", "800", "--level", "200"],
    ["--view", "superior", "--mode", "iso", "--iso", "200", "--ortho"],
    ["--view", "posterior", "--preset", "ct-soft-tissue", "--quality", "2"],
    ["--mode", "slice", "--slab", "6", "--slab-mode", "avg", "--view", "right"],
    ["--camera", "CAM", "--mode", "mip"],
    ["--camera", "CAM", "--ortho", "--preset", "ct-vessels", "--window", "400", "--level", "40"],
    ["--mode", "slice", "--slab", "4", "--slab-mode", "minip", "--window", "2000", "--level", "0"],
    ["--clip-plane", "PLANE"],
    ["--camera", "CAM", "--mode", "mip", "--clip-box", "BOX", "--clip-plane", "PLANE"],
    ["--camera", "CAM", "--near", "330", "--far", "480"],
]


def oblique_camera(path):
    """An oblique camera 400 mm from the store's centre (EYE,CENTER,UP as gvx-snap wants)."""
    c, _ = store_geometry(path)
    eye = c + 400 * np.array([0.6, -0.7, 0.38]) / np.linalg.norm([0.6, -0.7, 0.38])
    return ",".join(f"{v:.6f}" for v in [*eye, *c, 0, 0, 1])


def snap_cli(rn, volume, out, *opts):
    """``python -m gvx_client snap`` against node ``rn`` for ``volume`` into ``out``: the
    completed process (exit code and output captured, not checked)."""
    return subprocess.run([sys.executable, "-m", "gvx_client", "snap", "--render", rn.addr,
                           "--volume", volume, "-o", out, *[str(o) for o in opts]],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT / "client")})


def clip_args(path):
    """An oblique clip plane through the store's centre and a box around it, as gvx-snap's
    --clip-plane NX,NY,NZ,OFFSET and --clip-box X0,Y0,Z0,X1,Y1,Z1 take them (mm)."""
    c, ext = store_geometry(path)
    n = np.array([0.4, 1.0, -0.3])
    plane = ",".join(f"{v:.6f}" for v in [*n, n @ c])
    box = ",".join(f"{v:.6f}" for v in [*(c - 0.3 * ext), *(c + 0.35 * ext)])
    return {"PLANE": plane, "BOX": box}


@pytest.mark.parametrize("opts", SNAP_CASES, ids=lambda o: "_".join(x.strip("-") for x in o)[:40])
def test_snap_cli_equals_gvx_snap(node, stores, tmp_path, opts):
    bs, rn, rc = node
    size = ["--size", "96x80"]
    clips = clip_args(stores / "ct_b.gvx")
    opts = [oblique_camera(stores / "ct_b.gvx") if o == "CAM" else clips.get(o, o) for o in opts]
    out = tmp_path / "svc.png"
    r = snap_cli(rn, "ct_b", out, *size, *opts)
    assert r.returncode == 0, r.stderr
    got = np.asarray(Image.open(out).convert("RGB")).astype(np.float64)
    want = snap(stores, "ct_b", tmp_path / "core.png", *size, "--device", "cpu", *opts)
    assert got.shape == want.shape == (80, 96, 3)
    assert rms(got, want) <= 1.0, opts
    assert want.std() > 0


def test_snap_cli_refuses_an_empty_clip_box(stores, procs, tmp_path):
    """A --clip-box that keeps none of the volume (outside it, flat along an axis, a point) is
    refused by python -m gvx_client snap as by gvx-snap (tests/test_snap.py): exit 2, the reason
    naming the option, no file and no image asked of the node (it would render an empty one).
    Corners given in the other order are a box all the same, as for gvx-snap."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--log-requests")  # logs every RenderImage session's end
    store = stores / "ct_b.gvx"
    c, ext = store_geometry(store)

    def both(box, out):
        arg = ",".join(f"{v:.4f}" for v in box)
        svc = snap_cli(rn, "ct_b", out, "--size", "48x40", "--clip-box", arg)
        core = run([tool("gvx-snap"), store, "-o", tmp_path / "core.png", "--device", "cpu",
                    "--size", "48x40", "--clip-box", arg], check=False, timeout=120)
        return svc, core

    far = c + 2 * ext
    for box in ([*far, *(far + 10)], [*c, *(c + [10, 0, 10])], [*(c - 5), *(c - 5)]):
        out = tmp_path / "svc.png"
        svc, core = both(box, out)
        assert core.returncode == 2 and "empty" in core.stderr, (box, core.stderr)
        assert svc.returncode == 2, (box, svc.stderr)
        last = svc.stderr.strip().splitlines()[-1]
        assert "--clip-box" in last and "the box is empty" in last, (box, svc.stderr)
        assert not out.exists() and not (tmp_path / "core.png").exists(), box
    assert "RenderImage done" not in rn.stderr()
    lo, hi = c - 0.3 * ext, c + 0.35 * ext
    svc, core = both([*hi, *lo], tmp_path / "svc.png")
    assert svc.returncode == 0 and core.returncode == 0, (svc.stderr, core.stderr)
    a = np.asarray(Image.open(tmp_path / "svc.png").convert("RGB")).astype(np.float64)
    assert rms(a, np.asarray(Image.open(tmp_path / "core.png")).astype(np.float64)) <= 1.0
    assert a.mean() > 1  # the box keeps part of the phantom


def test_snap_cli_exit_for_a_volume_id_is_the_same_with_a_clip_box(stores, procs, tmp_path):
    """--clip-box makes the CLI open a session first, for the volume's geometry; a malformed
    volume id (INVALID_ARGUMENT from the node) was exit 2 without --clip-box and 1 with it.
    An unknown one is NOT_FOUND, exit 1, either way. No file in any case."""
    brickstore, node = procs
    rn = node(brickstore(stores).addr)
    box = clip_args(stores / "ct_b.gvx")["BOX"]
    out = tmp_path / "o" / "v.png"
    out.parent.mkdir()
    for vid, code, want in (("../ct_b", "INVALID_ARGUMENT", 2), ("nosuch", "NOT_FOUND", 1)):
        for extra in ([], ["--clip-box", box]):
            r = snap_cli(rn, vid, out, "--size", "48x40", *extra)
            assert r.returncode == want and code in r.stderr, (vid, extra, r.stderr)
            assert "Traceback" not in r.stderr and os.listdir(out.parent) == [], (vid, extra)


def test_snap_cli_notes_options_the_mode_does_not_read(stores, procs, tmp_path):
    """As gvx-snap: --preset with --mode mip, --window with DVR (and the like) are rendered all
    the same, with a note naming the option and the mode; the image is the one without them,
    and the options a mode reads get no note."""
    brickstore, node = procs
    rn = node(brickstore(stores).addr)

    def svc(out, *opts):
        r = snap_cli(rn, "ct_b", out, "--size", "48x40", *opts)
        assert r.returncode == 0, (opts, r.stderr)
        return [ln for ln in r.stderr.splitlines() if "has no effect" in ln]

    for mode, extra, named in (
            (["--mode", "mip"], ["--preset", "ct-soft-tissue", "--iso", "100", "--no-shading"],
             ["--preset", "--iso", "--no-shading"]),
            (["--mode", "dvr"], ["--window", "400", "--level", "40", "--slab", "5"],
             ["--window/--level", "--slab"]),
            (["--mode", "slice"], ["--slab-mode", "minip"], ["--slab-mode"])):
        assert svc(tmp_path / "plain.png", *mode) == []
        notes = svc(tmp_path / "noted.png", *mode, *extra)
        assert len(notes) == len(named), (mode, notes)
        for opt, ln in zip(named, notes):
            assert opt in ln and f"in {mode[1]} mode" in ln, (opt, ln)
        a = np.asarray(Image.open(tmp_path / "plain.png"))
        assert np.array_equal(a, np.asarray(Image.open(tmp_path / "noted.png"))), mode
    assert svc(tmp_path / "u.png", "--mode", "slice", "--slab", "4", "--slab-mode", "minip",
               "--window", "400", "--level", "40") == []


def test_snap_cli_views_the_node_refuses_and_failed_writes(stores, procs, tmp_path):
    """A view the node refuses as INVALID_ARGUMENT (an unknown preset, eye = centre, a clip
    plane without a normal) is a usage error as gvx-snap's checks make it: exit 2 with the
    node's reason, no file (it was exit 1). A write that fails (here the file size limit, under
    the depth) prints one line, exit 1, and leaves neither the image nor the depth (it printed a
    traceback and kept the image)."""
    import resource

    brickstore, node = procs
    rn = node(brickstore(stores).addr)
    out = tmp_path / "o" / "v.png"
    out.parent.mkdir()
    for opts in (["--preset", "nosuch"], ["--camera", "0,0,0,0,0,0,0,0,1"],
                 ["--clip-plane", "0,0,0,5"]):
        r = snap_cli(rn, "ct_b", out, "--size", "48x40", *opts)
        assert r.returncode == 2 and "INVALID_ARGUMENT" in r.stderr, (opts, r.stderr)
        assert "Traceback" not in r.stderr and os.listdir(out.parent) == [], opts
    r = snap_cli(rn, "ct_b", out, "--size", "48x40")
    assert r.returncode == 0, r.stderr
    os.remove(out)
    # 48x40 PNG: some kB; the depth: 7,680 bytes. A 4 kB file size limit stops the depth.
    limit = lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))  # noqa: E731
    r = subprocess.run([sys.executable, "-m", "gvx_client", "snap", "--render", rn.addr,
                        "--volume", "ct_b", "-o", out, "--size", "48x40", "--mode", "mip",
                        "--depth", out.parent / "d.raw"],
                       capture_output=True, text=True, timeout=120, preexec_fn=limit,
                       env={**os.environ, "PYTHONPATH": str(ROOT / "client")})
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert "cannot write" in r.stderr and "nothing written" in r.stderr, r.stderr
    assert os.listdir(out.parent) == [], os.listdir(out.parent)


def test_snap_cli_interrupted_while_writing_leaves_no_file(node, tmp_path, monkeypatch):
    """Ctrl-C (or any error that is not an OSError) while the files were written left the
    image's temporary file (v.png.tmp-PID) beside -o; only an OSError removed it."""
    from gvx_client import __main__ as cli

    bs, rn, rc = node
    real_save = Image.Image.save

    def save_then_interrupt(self, fp, *args, **kw):
        real_save(self, fp, *args, **kw)  # the whole PNG under its temporary name, then ^C
        raise KeyboardInterrupt

    monkeypatch.setattr(Image.Image, "save", save_then_interrupt)
    out = tmp_path / "o" / "v.png"
    out.parent.mkdir()
    with pytest.raises(KeyboardInterrupt):
        cli.snap(["--render", rn.addr, "--volume", "ct_b", "-o", out, "--size", "48x40",
                  "--depth", out.parent / "d.raw"])
    assert os.listdir(out.parent) == [], os.listdir(out.parent)


def test_snap_cli_terminated_while_writing_leaves_no_file(node, tmp_path):
    """SIGTERM (a job killed by its scheduler, a closed terminal's SIGHUP) while the files were
    written: the process died at once and left the image's temporary file beside -o; the
    command now ends as SystemExit(128 + signal) where it stands, and its clean-up runs."""
    bs, rn, rc = node
    out = tmp_path / "o" / "v.png"
    out.parent.mkdir()
    script = f"""
import os, runpy, signal, sys
from PIL import Image
real_save = Image.Image.save
def save_then_terminated(self, fp, *args, **kw):
    real_save(self, fp, *args, **kw)  # the whole PNG under its temporary name, then SIGTERM
    os.kill(os.getpid(), signal.SIGTERM)
Image.Image.save = save_then_terminated
sys.argv = ["gvx_client", "snap", "--render", {rn.addr!r}, "--volume", "ct_b", "-o", {str(out)!r},
            "--size", "48x40", "--depth", {str(out.parent / "d.raw")!r}]
runpy.run_module("gvx_client", run_name="__main__")  # python -m gvx_client, Image.save patched
"""
    env = {**os.environ, "PYTHONPATH": str(ROOT / "client")}
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                       env=env)
    assert r.returncode == 128 + signal.SIGTERM, (r.returncode, r.stderr)
    assert os.listdir(out.parent) == [], os.listdir(out.parent)


def test_snap_cli_does_not_write_through_a_planted_temporary_name(node, tmp_path):
    """The temporary names beside -o were predictable (-o's name, ".tmp-", the pid) and opened
    without exclusive creation: a symlink planted there by someone else was written through
    (its target got the PNG) and then renamed onto -o. Now the names cannot be guessed and are
    created exclusively; the planted links and their targets are left as they were."""
    from gvx_client import __main__ as cli

    bs, rn, rc = node
    out = tmp_path / "o" / "v.png"
    out.parent.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("not yours")
    planted = [out.parent / f"{name}.tmp-{os.getpid()}" for name in ("v.png", "d.raw", "d.raw.json")]
    for p in planted:
        p.symlink_to(victim)
    assert cli.snap(["--render", rn.addr, "--volume", "ct_b", "-o", str(out), "--size", "48x40",
                     "--depth", str(out.parent / "d.raw")]) == 0
    assert victim.read_text() == "not yours"
    assert not out.is_symlink() and Image.open(out).size == (48, 40)
    assert all(p.is_symlink() for p in planted)
    assert sorted(os.listdir(out.parent)) == sorted(["v.png", "d.raw", "d.raw.json"] +
                                                    [p.name for p in planted])


class _RenderImageProxy(render_pb2_grpc.RenderServicer):
    """A render node in front of a real one that edits each RenderImage answer (``edit(resp)``):
    what a node that misbehaves could send. Its other calls are UNIMPLEMENTED."""

    def __init__(self, addr, edit):
        self.stub = render_pb2_grpc.RenderStub(grpc.insecure_channel(addr))
        self.edit = edit

    def RenderImage(self, request, context):
        resp = self.stub.RenderImage(request, timeout=context.time_remaining())
        self.edit(resp)
        return resp


def test_snap_cli_a_frame_that_is_not_what_it_says(stores, procs, tmp_path):
    """A node whose answer holds a depth of the wrong length, or an image of another size than
    the frame says: python -m gvx_client snap printed numpy's traceback ("cannot reshape"), or
    wrote the image of the other size; now one line, exit 1, and no file."""
    from concurrent import futures

    brickstore, node = procs
    rn = node(brickstore(stores).addr)

    def short_depth(resp):
        resp.frame.depth = resp.frame.depth[:-4]

    def other_size(resp):
        im = Image.open(io.BytesIO(resp.frame.image))
        b = io.BytesIO()
        im.resize((im.width - 1, im.height)).save(b, format="PNG")
        resp.frame.image = b.getvalue()

    out = tmp_path / "o" / "v.png"
    out.parent.mkdir()
    for edit, why in ((short_depth, "its depth holds 7676 bytes, not the 7680"),
                      (other_size, "its image decodes to 47x40 pixels, not 48x40")):
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
        render_pb2_grpc.add_RenderServicer_to_server(_RenderImageProxy(rn.addr, edit), server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        try:
            proxy = types.SimpleNamespace(addr=f"127.0.0.1:{port}")
            r = snap_cli(proxy, "ct_b", out, "--size", "48x40", "--depth", out.parent / "d.raw")
        finally:
            server.stop(None)
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
        last = r.stderr.strip().splitlines()[-1]
        assert "bad frame from the node" in last and why in last, r.stderr
        assert os.listdir(out.parent) == [], os.listdir(out.parent)


class _VolumeProxy(brickstore_pb2_grpc.BrickStoreServicer):
    """A brick store in front of a real one that edits each Volume (``edit(v)``): what a
    server that is not GVX's could send."""

    def __init__(self, addr, edit):
        self.stub = brickstore_pb2_grpc.BrickStoreStub(grpc.insecure_channel(addr))
        self.edit = edit

    def ListVolumes(self, request, context):
        return self.stub.ListVolumes(request)

    def GetVolume(self, request, context):
        v = self.stub.GetVolume(request)
        self.edit(v)
        return v

    def GetBrickIndex(self, request, context):
        yield from self.stub.GetBrickIndex(request)

    def FetchBricks(self, request, context):
        yield from self.stub.FetchBricks(request)


def serve_proxy(proxy):
    """Starts a gRPC server for a BrickStoreServicer on a loopback port; returns it and its
    address."""
    from concurrent import futures

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    brickstore_pb2_grpc.add_BrickStoreServicer_to_server(proxy, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    return server, f"127.0.0.1:{port}"


def test_volume_with_an_apron_beyond_the_cap_is_refused(stores, procs):
    """A brick store that claims an apron of 17 (the format's cap is 16; one brick at brick 256
    and apron 256 would be 1.8 GB): the render node refuses to open a session on it, naming the
    brick geometry in its log, and so does the Python brick store client; the same proxy with the store's
    own apron serves a session as usual."""
    brickstore_proc, node = procs
    bs = brickstore_proc(stores)
    for apron, ok in ((1, True), (17, False)):
        server, addr = serve_proxy(_VolumeProxy(bs.addr, lambda v: setattr(v, "apron", apron)))
        try:
            rn = node(addr)
            rc = render.connect(rn.addr, timeout=30)
            try:
                if ok:
                    with rc.open_session("ct_b") as s:
                        assert list(s.info.volume.dims) == [64, 48, 40]
                    continue
                with pytest.raises(grpc.RpcError) as e:
                    rc.open_session("ct_b")
                assert e.value.code() == grpc.StatusCode.INTERNAL, e.value
                assert "cannot load the volume" in e.value.details(), e.value.details()
                assert "brick size or apron outside" in rn.stderr(), rn.stderr()
                c = brickstore.connect(addr, timeout=10)
                with pytest.raises(RuntimeError, match="apron 17"):
                    c.get_volume("ct_b")
            finally:
                rc.close()
        finally:
            server.stop(0)


def _edit_first_entry(**fields):
    """An edit for _VolumeProxy: the first entry of the inline index gets ``fields`` (a constant
    one loses its payload extent), with the index's CRC made to match: a well-formed answer that
    no GVX brick store sends."""
    from gvx_client.store import _ENTRY, crc32c

    def edit(v):
        entries = np.frombuffer(v.index_entries, dtype=_ENTRY).copy()
        assert entries.size, "the index is not inline"
        first = entries[0:1]
        for k, x in fields.items():
            first[k] = x
        if first["flags"][0] & 1:
            first["offset"] = first["stored_bytes"] = first["codec"] = first["crc32c"] = 0
        entries[0:1] = first
        v.index_entries = entries.tobytes()
        v.index_crc32c = crc32c(v.index_entries)

    return edit


@pytest.mark.parametrize("edit, reason", [
    (_edit_first_entry(flags=1, value=np.nan), "is constant with value nan, which is not a uint16 value"),
    (_edit_first_entry(min=9.0, max=5.0), "has range [9, 5], not finite with min <= max"),
    (_edit_first_entry(max=np.inf), "not finite with min <= max"),
    (_edit_first_entry(flags=2), "is marked subtree-constant but is not constant with min == max"),
    (lambda v: setattr(v, "value_min", float("nan")), "volume has a non-finite value range"),
    (lambda v: (setattr(v, "value_min", 10.0), setattr(v, "value_max", 5.0)),
     "volume has a value range [10.000000, 5.000000] reversed"),
], ids=["constant-nan", "range-reversed", "range-inf", "subtree-flag", "value-min-nan",
        "value-range-reversed"])
def test_volume_the_store_reader_would_refuse_is_refused(stores, procs, edit, reason):
    """What the store reader refuses in a store (EntryProblem, ValueRangeProblem), the render
    node refuses in a brick store's answer, its CRC right: a constant brick of NaN (for a uint16
    volume: filled through a conversion whose result is undefined), an entry's range reversed or
    infinite, the subtree-constant flag on a brick that varies (the renderer skips and stops
    refining by these), a NaN or reversed value range (a black image). The open is INTERNAL
    and the node's log says why; before, only the NaN constant was refused."""
    brickstore_proc, node = procs
    bs = brickstore_proc(stores)
    server, addr = serve_proxy(_VolumeProxy(bs.addr, edit))
    try:
        rn = node(addr)
        rc = render.connect(rn.addr, timeout=30)
        try:
            with pytest.raises(grpc.RpcError) as e:
                rc.open_session("ct_b")
            assert e.value.code() == grpc.StatusCode.INTERNAL, e.value
            assert "cannot load the volume" in e.value.details(), e.value.details()
            assert reason in rn.stderr(), rn.stderr()
        finally:
            rc.close()
    finally:
        server.stop(0)


class _LongIndexProxy(_VolumeProxy):
    """A brick store in front of a real one that sends every index by GetBrickIndex (none
    inline), and while ``flood`` is set follows the true index with up to ``extra`` chunks of
    1 MiB of entries whose ``first`` follow on: an index far longer than the volume's geometry
    allows, as a server that is not GVX's could send without end. ``sent`` counts the extra
    chunks its streams gave gRPC; ``ended`` is set when such a stream is over."""

    def __init__(self, addr, extra):
        super().__init__(addr, self._not_inline)
        self.flood, self.extra, self.sent = True, extra, 0
        self.ended = threading.Event()

    @staticmethod
    def _not_inline(v):
        v.index_inline = False
        v.index_entries = b""

    def GetBrickIndex(self, request, context):
        from gvx_client._proto import brickstore_pb2

        first = 0
        for c in self.stub.GetBrickIndex(request):
            first += len(c.index_entries) // 32
            yield c
        if not self.flood:
            return
        context.add_callback(self.ended.set)
        zeros = bytes(1 << 20)
        for _ in range(self.extra):
            self.sent += 1
            yield brickstore_pb2.BrickIndexChunk(first=first, index_entries=zeros)
            first += len(zeros) // 32


def _peak_rss_kb(proc):
    """The process's peak resident set (VmHWM of /proc/PID/status), in KiB."""
    status = Path(f"/proc/{proc.proc.pid}/status").read_text()
    return int(re.search(r"^VmHWM:\s+(\d+) kB", status, re.M).group(1))


def test_an_index_longer_than_the_geometry_is_refused_as_it_comes(stores, procs, tmp_path):
    """A brick store (here a proxy in front of a real one) whose GetBrickIndex goes on past the
    index the volume's geometry allows, with 256 MiB more: the render node refuses the open
    (INTERNAL, "cannot load the volume's index") at the chunk that passes the index's size,
    naming the volume and the sizes in its log, and cancels the stream, so it takes only what
    gRPC had in flight (not the 256 MiB) and its peak memory stays far below them. It used to
    append every chunk before it checked the size, so a stream without end grew it until it was
    killed. The brick store is not taken for down: the same node then opens the volume from an
    honest stream and renders it as the render core does. The Python client refuses it too."""
    brickstore_proc, node = procs
    bs = brickstore_proc(stores)
    honest = brickstore.connect(bs.addr, timeout=10)
    want = len(honest.get_volume("ct_b").entries) * 32  # every variant's, as the node asks
    honest.close()
    extra = 256
    proxy = _LongIndexProxy(bs.addr, extra)
    server, addr = serve_proxy(proxy)
    try:
        rn = node(addr)
        rc = render.connect(rn.addr, timeout=30)
        try:
            peak_before = _peak_rss_kb(rn)
            with pytest.raises(grpc.RpcError) as e:
                rc.open_session("ct_b")
            assert e.value.code() == grpc.StatusCode.INTERNAL, e.value
            assert "cannot load the volume" in e.value.details(), e.value.details()
            assert proxy.ended.wait(30), "the proxy's index stream did not end"
            assert proxy.sent < extra // 4, proxy.sent  # cancelled: gRPC's windows, no more
            grown_mb = (_peak_rss_kb(rn) - peak_before) / 1024
            assert grown_mb < extra // 4, grown_mb
            log = rn.stderr()
            assert re.search(rf"volume ct_b: the brick store's GetBrickIndex stream sent more "
                             rf"than the {want} bytes of the volume's index \(\d+ entries of 32 "
                             rf"bytes\): \d+ bytes received; stream cancelled", log), log
            assert "unreachable" not in log, log
            c = brickstore.connect(addr, timeout=30)
            proxy.ended.clear()
            with pytest.raises(brickstore.BrickIndexError,
                               match=rf"ct_b: the brick index stream sent more than the {want} "
                                     r"bytes of the volume's index \(\d+ bytes received\); "
                                     r"stream cancelled"):
                c.get_volume("ct_b")
            assert proxy.ended.wait(30), "the proxy's index stream did not end"
            assert proxy.sent < 2 * (extra // 4), proxy.sent
            c.close()
            proxy.flood = False
            with rc.open_session("ct_b") as s:
                s.set_view(size=(64, 64), view="anterior", quality=2.0)
                last = stream_until_converged(s)[-1]
            core = snap(stores, "ct_b", tmp_path / "core.png", "--size", "64x64", "--device",
                        "cpu", "--view", "anterior", "--quality", "2")
            assert rms(rgb(last.rgba), core) <= 1.0
            assert core.mean() > 5
        finally:
            rc.close()
    finally:
        server.stop(0)


class _ClaimingProxy(_VolumeProxy):
    """A brick store in front of a real one whose GetVolume claims other level-0 dims (``dims``,
    with the levels and the brick count that follow from them, so that the geometry checks
    pass; the index not inline), as a store of a volume that large would. ``index_calls``
    counts its GetBrickIndex calls, which it passes on to the real store."""

    def __init__(self, addr, dims):
        super().__init__(addr, self._claim)
        self.dims, self.index_calls = dims, 0

    def _claim(self, v):
        from gvx_client.store import _pyramid

        levels, count = _pyramid(self.dims, v.brick_size, "claimed")
        v.ClearField("dims")
        v.dims.extend(self.dims)
        v.ClearField("levels")
        for lv in levels:
            v.levels.add(dims=lv.dims, bricks=lv.bricks, first=lv.first)
        v.brick_count = count
        v.index_inline = False
        v.index_entries = b""

    def GetBrickIndex(self, request, context):
        self.index_calls += 1
        yield from self.stub.GetBrickIndex(request)


def claimed_index_mib(bs_addr, vid, dims):
    """The MiB of every variant's index that a volume `vid` of level-0 `dims` would have."""
    from gvx_client.store import _pyramid

    c = brickstore.connect(bs_addr, timeout=10)
    v = c.get_volume_message(vid, all_variants=True)
    c.close()
    return _pyramid(dims, v.brick_size, vid)[1] * max(1, v.variants) * 32 / (1 << 20)


def test_an_index_over_max_index_mb_is_refused_before_it_is_read(stores, procs):
    """A brick store whose geometry claims an enormous brick count (524288 voxels a side in
    bricks of 16, an index of 3.9 PB; every geometry check passes, as it would for
    a volume that large): the node asked for the index and took it as it came, as far as the
    geometry allowed, until it ran out of memory. Now --max-index-mb (default 4096) is checked
    against the size that follows from the geometry before any of the index is asked for or
    allocated: RESOURCE_EXHAUSTED naming the option, one log line with the volume id and the
    sizes, no GetBrickIndex, and the store not taken for down. A claimed index of about 100 MiB
    is refused under --max-index-mb 64 and asked for under 128 (the real store's index then has
    the wrong size: INTERNAL)."""
    brickstore_proc, node = procs
    bs = brickstore_proc(stores)
    huge, large = (1 << 19,) * 3, (1600,) * 3
    mib = claimed_index_mib(bs.addr, "ct_b", large)
    assert 64 < mib < 128, mib
    assert claimed_index_mib(bs.addr, "ct_b", huge) > 3e9
    for dims, flags, refused in ((huge, (), True), (large, ("--max-index-mb", "64"), True),
                                 (large, ("--max-index-mb", "128"), False)):
        proxy = _ClaimingProxy(bs.addr, dims)
        server, addr = serve_proxy(proxy)
        rn = node(addr, *flags)
        rc = render.connect(rn.addr, timeout=30)
        try:
            with pytest.raises(grpc.RpcError) as e:
                rc.open_session("ct_b")
            log = rn.stderr()
            if not refused:
                assert e.value.code() == grpc.StatusCode.INTERNAL, e.value
                assert "brick index has the wrong size" in log, log
                assert proxy.index_calls == 1
                continue
            limit = flags[1] if flags else "4096"
            assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, e.value
            assert f"--max-index-mb ({limit})" in e.value.details(), e.value.details()
            assert proxy.index_calls == 0
            x, y, z = dims
            assert re.search(rf"gvx-render: volume ct_b: its brick index would take \d+ bytes "
                             rf"\([\d.e+]+ MiB: \d+ entries of 32 bytes, for {x}x{y}x{z} voxels "
                             rf"in bricks of 16\), more than --max-index-mb {limit}; not loaded",
                             log), log
            assert "unreachable" not in log, log
            # The node goes on: the store's own geometry opens.
            proxy.dims = (64, 48, 40)
            with rc.open_session("ct_b") as s:
                assert list(s.info.volume.dims) == [64, 48, 40]
        finally:
            rc.close()
            rn.stop()
            server.stop(0)


class _ChunkingProxy(_VolumeProxy):
    """A brick store in front of a real one that passes each Volume through ``volume(v)`` and,
    where ``chunked`` is set, sends its index by GetBrickIndex (none inline) in chunks of 1, 2,
    3, 5 and 7 entries in turn (the real store sends chunks of 1 MiB, one for these volumes),
    passed through ``chunks(list)``."""

    def __init__(self, addr):
        super().__init__(addr, self._edit)
        self.volume = self.chunks = None
        self.chunked = True

    def _edit(self, v):
        if self.chunked:
            v.index_inline = False
            v.index_entries = b""
        if self.volume:
            self.volume(v)

    def GetBrickIndex(self, request, context):
        from gvx_client._proto import brickstore_pb2

        raw = b"".join(c.index_entries for c in self.stub.GetBrickIndex(request))
        out, at, sizes = [], 0, (1, 2, 3, 5, 7)
        while at < len(raw):
            n = sizes[len(out) % len(sizes)] * 32
            out.append(brickstore_pb2.BrickIndexChunk(first=at // 32, index_entries=raw[at:at + n]))
            at += n
        yield from (self.chunks(out) if self.chunks else out)


def _flip_index_byte(v):
    if not v.index_entries:  # a GetVolume that omits the index
        return
    b = bytearray(v.index_entries)
    b[3 * 32 + 20] ^= 0x40  # entry 3's max: still a plausible entry
    v.index_entries = bytes(b)


def _half_entry(chunks):
    """16 bytes of the second chunk sent with the first: the second starts mid-entry."""
    chunks[0].index_entries, chunks[1].index_entries = (
        chunks[0].index_entries + chunks[1].index_entries[:16], chunks[1].index_entries[16:])
    return chunks


def _swapped(chunks):
    """Chunks 1 and 2 swapped, with firsts that agree with the new order: only the CRC tells."""
    chunks[1], chunks[2] = chunks[2], chunks[1]
    n = 0
    for c in chunks:
        c.first, n = n, n + len(c.index_entries) // 32
    return chunks


def _one_entry_too_many(chunks):
    from gvx_client._proto import brickstore_pb2

    last = chunks[-1]
    return chunks + [brickstore_pb2.BrickIndexChunk(
        first=last.first + len(last.index_entries) // 32, index_entries=last.index_entries[:32])]


def test_the_index_is_checked_as_it_arrives_in_many_chunks(stores, procs):
    """The node receives a GetBrickIndex stream straight into the entries it keeps (it used to
    gather it in a copy first), so the checks of each chunk and of the whole are made on those:
    an index that comes in many chunks of a few entries (none on a 1 MiB boundary) opens and
    renders as the same volume read inline does, image for image; one whose chunk starts mid
    entry or out of order, one cut short or one entry long, one whose chunks come reordered
    with firsts to match, or an inline index with a byte changed or an entry missing, is
    INTERNAL ("cannot load the volume's index") with the reason in the log, and nothing of it
    is loaded: the same node then opens the honest stream."""
    brickstore_proc, node = procs
    bs = brickstore_proc(stores)
    proxy = _ChunkingProxy(bs.addr)
    server, addr = serve_proxy(proxy)
    direct = node(bs.addr)
    rn = node(addr)
    rc = render.connect(rn.addr, timeout=30)
    dc = render.connect(direct.addr, timeout=30)
    refusals = [
        (dict(chunks=_half_entry), "brick index chunks out of order"),
        (dict(chunks=lambda c: c[:1] + c[2:]), "brick index chunks out of order"),
        (dict(chunks=_swapped), "brick index fails its CRC-32C"),
        (dict(chunks=lambda c: c[:-1]), "brick index has the wrong size"),
        (dict(chunks=_one_entry_too_many),
         "the brick store's GetBrickIndex stream sent more than the"),
        (dict(chunked=False, volume=_flip_index_byte), "brick index fails its CRC-32C"),
        (dict(chunked=False, volume=lambda v: setattr(v, "index_entries", v.index_entries[32:])),
         "brick index has the wrong size"),
    ]
    try:
        for edit, why in refusals:
            proxy.chunked, proxy.volume, proxy.chunks = True, None, None
            for k, val in edit.items():
                setattr(proxy, k, val)
            with pytest.raises(grpc.RpcError) as e:
                rc.open_session("ct_b")
            assert e.value.code() == grpc.StatusCode.INTERNAL, (edit, e.value)
            assert "cannot load the volume" in e.value.details(), e.value.details()
            log = rn.stderr()
            assert f"gvx-render: volume ct_b: {why}" in log, (edit, log)
        assert "volume ct_b loaded" not in log and "unreachable" not in log, log
        proxy.chunked, proxy.volume, proxy.chunks = True, None, None
        for vid in ("ct_b", "ct_a"):
            view = dict(size=(64, 48), view="anterior", quality=2.0)
            got, _ = rc.render_image(vid, **view)
            want, _ = dc.render_image(vid, **view)
            assert got.tobytes() == want.tobytes(), vid
            assert rgb(got).mean() > 5, vid
        assert rn.stderr().count("volume ct_b loaded") == 1, rn.stderr()
    finally:
        rc.close()
        dc.close()
        server.stop(0)


def test_notes_of_the_store_reach_the_client(stores, procs, tmp_path):
    """A DICOM series without PixelSpacing is stored with 1 mm pixels and a note saying so
    (gvx-prefilter); the node passes the store's notes on, in OpenSession's answer and in
    RenderImage's, and ``python -m gvx_client snap`` prints them, so that the image's distances
    are not taken for millimetres. A store without notes gives none."""
    pytest.importorskip("pydicom")
    from test_readers import series_without_pixel_spacing

    root = tmp_path / "root"
    root.mkdir()
    shutil.copy(stores / "ct_b.gvx", root / "ct_b.gvx")
    series_without_pixel_spacing(tmp_path / "dcm")
    run([tool("gvx-prefilter"), tmp_path / "dcm", "-o", root / "nospacing.gvx", "--quiet"])
    brickstore_proc, node = procs
    rn = node(brickstore_proc(root).addr)
    with render.connect(rn.addr, timeout=30) as rc:
        with rc.open_session("nospacing") as s:
            notes = list(s.info.notes)
        with rc.open_session("ct_b") as s:
            assert list(s.info.notes) == []
        assert len(notes) == 1 and notes[0].startswith("no PixelSpacing: 1 mm pixels assumed"), notes
        view = render.make_view(size=(32, 32), mode="mip")
        assert rc.render_image_frame("nospacing", view, timeout_ms=20000).notes == tuple(notes)
        assert rc.render_image_frame("ct_b", view, timeout_ms=20000).notes == ()
    r = snap_cli(rn, "nospacing", tmp_path / "n.png", "--size", "32x32", "--mode", "mip")
    assert r.returncode == 0, r.stderr
    assert f"gvx_client snap: note: {notes[0]}" in r.stderr, r.stderr
    r = snap_cli(rn, "ct_b", tmp_path / "b.png", "--size", "32x32")
    assert r.returncode == 0 and "note:" not in r.stderr, r.stderr
    # --stats carries them as gvx-snap's does.
    for vid, want in (("nospacing", notes), ("ct_b", [])):
        r = snap_cli(rn, vid, tmp_path / "s.png", "--size", "32x32", "--mode", "mip", "--stats")
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout.splitlines()[-1])["notes"] == want, r.stdout


def test_render_image_depth(node, stores, tmp_path):
    bs, rn, rc = node
    f = rc.render_image_frame("ct_c", size=(64, 64), view="left", mode="iso", iso=200, depth=True)
    assert f.converged and f.depth.shape == (64, 64) and f.rgba.shape == (64, 64, 4)
    run([tool("gvx-snap"), stores / "ct_c.gvx", "-o", tmp_path / "d.png", "--size", "64x64",
         "--view", "left", "--mode", "iso", "--iso", "200", "--device", "cpu",
         "--depth", tmp_path / "d.raw"])
    want = np.fromfile(tmp_path / "d.raw", "<f4").reshape(64, 64)
    # +inf where nothing was hit, in gvx-snap's file as on the wire.
    hit = np.isfinite(want)
    assert not hit.all()
    assert hit.any() and np.ptp(want[hit]) > 1.0  # a surface, not a constant
    np.testing.assert_array_equal(np.isfinite(f.depth), hit)
    np.testing.assert_allclose(f.depth[hit], want[hit], rtol=1e-5, atol=1e-3)
    # RAW RGBA8 is the PNG's pixels.
    raw = rc.render_image_frame("ct_c", size=(64, 64), view="left", mode="iso", iso=200,
                                encoding=pb.IMAGE_ENCODING_RAW)
    assert raw.encoding == pb.IMAGE_ENCODING_RAW
    np.testing.assert_array_equal(raw.rgba, f.rgba)


def test_latest_wins(node, stores):
    bs, rn, rc = node
    with rc.open_session("ct_a") as s:
        n = 40
        for i in range(n):  # far faster than the CPU node renders
            seq = s.set_view(size=(192, 192), camera=[400 * np.cos(i / 6), 400 * np.sin(i / 6), 50,
                                                      0, 0, 0, 0, 0, 1])
        s.end_stream()
        frames = list(s.frames(timeout=30))
    answered = {f.sequence for f in frames}
    assert frames[-1].converged and frames[-1].sequence == seq
    assert sum(f.converged for f in frames) == 1  # superseded views never converge
    assert len(answered) < n / 2, f"stale views were queued: {sorted(answered)}"


def test_a_dragging_session_does_not_starve_the_others_of_its_volume(node, stores):
    """A client that drags (a new view every few ms, far faster than the CPU node renders) goes
    first with each new view, but the other sessions of the same volume still get frames: a
    RenderImage of that volume converges while the drag goes on (it used to wait until the drag
    stopped, and ended DEADLINE_EXCEEDED), and so does a second viewer's session."""
    bs, rn, rc = node
    stop = threading.Event()
    dragged = []

    with rc.open_session("ct_a") as drag, rc.open_session("ct_a") as other:
        def dragging():
            i = 0
            while not stop.is_set():
                a = i * 0.05
                drag.set_view(size=(256, 256), camera=[300 * np.cos(a), 300 * np.sin(a), 0, 0, 0, 0, 0, 0, 1])
                i += 1
                time.sleep(0.005)

        def draining():
            try:
                for f in drag.frames(timeout=60):
                    dragged.append(f.sequence)
                    if stop.is_set():
                        break
            except Exception:
                pass

        threads = [threading.Thread(target=dragging, daemon=True), threading.Thread(target=draining, daemon=True)]
        for t in threads:
            t.start()
        try:
            time.sleep(1.0)
            f = rc.render_image_frame("ct_a", size=(96, 96), view="left", timeout=45)
            assert f.converged
            other.set_view(size=(96, 96), view="anterior")
            assert stream_until_converged(other, timeout=45)[-1].converged
            assert dragged, "the dragging session got no frames"
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=10)


def test_two_sessions_two_volumes(node, stores, tmp_path):
    bs, rn, rc = node
    results = {}

    def drive(vid, view):
        with rc.open_session(vid) as s:
            s.set_view(size=SIZE, view=view)
            results[vid] = stream_until_converged(s)[-1]

    ts = [threading.Thread(target=drive, args=a) for a in (("ct_a", "left"), ("ct_c", "posterior"))]
    for t in ts:
        t.start()
    for t in ts:
        t.join(timeout=60)
    assert set(results) == {"ct_a", "ct_c"}
    for vid, view in (("ct_a", "left"), ("ct_c", "posterior")):
        want = snap(stores, vid, tmp_path / f"{vid}.png", "--size", "128x128", "--view", view,
                    "--device", "cpu")
        assert rms(rgb(results[vid].rgba), want) <= 1.0


def test_two_views_that_do_not_fit_together_settle(stores, procs):
    """Two sessions on one volume, each viewing one half of it (clip planes), with a cache
    (46 brick slots) that holds either half's bricks but not both. Each frame protected only its
    own bricks, so each session's frame evicted the other's and asked for its own again: both
    rendered some 480 frames a second and fetched about 6 MB a second for as long as they
    stayed open. The sessions' frames of one round now share a usage stamp: what does not fit
    renders coarser, and the fetching stops."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--max-volumes", "1", "--cache-gb", "0.0005", "--host-cache-gb", "0")
    rc = render.connect(rn.addr, timeout=60)
    late = {}  # session -> (frames, bytes fetched) from 8 s to 12 s after the views were set

    def watch(k, sess):
        t0 = time.monotonic()
        frames = fetched = 0
        try:
            for f in sess.frames(timeout=15):
                t = time.monotonic() - t0
                if t > 12:
                    break
                if t > 8:
                    frames += 1
                    fetched += f.stats.bytes_fetched
        except TimeoutError:  # quiet: a converged view that has nothing new to send
            pass
        late[k] = (frames, fetched)

    sessions = {k: rc.open_session("ct_a") for k in ("left", "right")}
    try:
        info = sessions["left"].info
        m = np.asarray(info.patient_matrix, dtype=np.float64).reshape(4, 4)
        centre = m @ np.append((np.asarray(info.volume.dims) - 1) / 2.0, 1.0)
        for k, sign in (("left", 1.0), ("right", -1.0)):  # x >= centre, x <= centre (LPS)
            sessions[k].set_view(size=(96, 96), view="anterior", quality=4.0,
                                 clip_plane=(sign, 0.0, 0.0, sign * centre[0]))
        ts = [threading.Thread(target=watch, args=kv) for kv in sessions.items()]
        for t in ts:
            t.start()
        for t in ts:
            t.join(timeout=40)
        assert set(late) == {"left", "right"}, late
        for k, (frames, fetched) in late.items():
            assert fetched == 0, f"session {k} still fetched {fetched} bytes in 4 s: {late}"
            assert frames < 100, f"session {k} still rendered {frames} frames in 4 s: {late}"
    finally:
        for sess in sessions.values():
            sess.close()
        rc.close()


def test_client_reconnects_soon_after_the_node_is_back(stores, procs):
    """A node down for 20 s and started again on the same port: the client's calls work again
    within a few seconds. With gRPC's default reconnect back-off (growing to 120 s) they kept
    failing with UNAVAILABLE for 8-14 s after the node was back; gvx_client caps it at 2 s."""
    brickstore, node = procs
    bs = brickstore(stores)
    port = free_port()
    rn = node(bs.addr, "--listen", f"127.0.0.1:{port}")
    rc = render.connect(rn.addr, timeout=5)
    assert [v.volume_id for v in rc.list_volumes()][:1] == ["ct_a"]
    rn.kill()
    t_down = time.monotonic()
    while time.monotonic() - t_down < 20:  # calls fail meanwhile, as the back-off grows
        with pytest.raises(grpc.RpcError):
            rc.list_volumes()
        time.sleep(0.5)
    rn = node(bs.addr, "--listen", f"127.0.0.1:{port}")
    t_up = time.monotonic()
    while True:
        try:
            rc.list_volumes()
            break
        except grpc.RpcError:
            assert time.monotonic() - t_up < 30, "no call worked within 30 s of the node's return"
            time.sleep(0.1)
    back = time.monotonic() - t_up
    # The capped back-off is at most about 2.4 s; 7 s leaves a slow machine room and still
    # catches the 8-14 s of gRPC's default.
    assert back < 7, f"calls failed for {back:.1f} s after the node was back"
    rc.close()


def coarse_session_then_store_killed(stores, procs):
    """A brick store on a port of its own and a node; a session of ct_a whose small view has
    converged with coarse levels only; then the brick store killed. (port, node, client,
    session)."""
    brickstore, node = procs
    port = free_port()
    bs = brickstore(stores, port)
    rn = node(bs.addr)
    rc = render.connect(rn.addr, timeout=30)
    s = rc.open_session("ct_a")
    s.set_view(size=(32, 32), view="anterior")
    stream_until_converged(s)
    bs.kill()
    return port, rn, rc, s


def test_brickstore_killed_and_restarted(stores, procs, tmp_path):
    brickstore, _ = procs
    # A small view converges with coarse levels only, and the brick store is killed...
    port, rn, rc, s = coarse_session_then_store_killed(stores, procs)
    # ...then a large one needs level 0, which is not cached: frames keep coming from the
    # cache, coarser, and say the brick store is gone.
    seq = s.set_view(size=(160, 160), view="anterior", quality=2.0)
    down = []
    t0 = time.monotonic()
    frames = s.frames(timeout=15)
    for f in frames:
        assert not f.converged, "converged without the brick store"
        if f.sequence == seq and not f.stats.brickstore_connected:
            down.append(f)
        if len(down) >= 3 and time.monotonic() - t0 > 1.0:
            break
    assert rn.alive()
    bs2 = brickstore(stores, port)
    assert bs2.port == port
    back = []
    for f in frames:
        back.append(f)
        if f.converged:
            break
    assert back[-1].converged and back[-1].stats.brickstore_connected
    assert sum(f.stats.bytes_fetched for f in back) > 0
    want = snap(stores, "ct_a", tmp_path / "w.png", "--size", "160x160", "--device", "cpu",
                "--quality", "2")
    assert rms(rgb(back[-1].rgba), want) <= 1.0
    s.close()
    rc.close()
    assert "brick store unreachable" in rn.stderr() and "brick store connected" in rn.stderr()


def test_disconnect_frees_session_and_limits(stores, procs):
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--max-sessions", "2", "--max-pixels", "40000")
    rc = render.connect(rn.addr, timeout=20)
    a = rc.open_session("ct_a")
    b = rc.open_session("ct_b")
    with pytest.raises(grpc.RpcError) as e:
        rc.open_session("ct_c")
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    # RenderImage counts against the limit too.
    with pytest.raises(grpc.RpcError) as e:
        rc.render_image("ct_a", size=(32, 32))
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    # A client that goes away frees its session.
    a.set_view(size=(64, 64))
    next(iter(a.frames(timeout=20)))
    a.cancel()
    deadline = time.monotonic() + 10
    c = None
    while time.monotonic() < deadline:
        try:
            c = rc.open_session("ct_c")
            break
        except grpc.RpcError as err:
            assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            time.sleep(0.1)
    assert c is not None, "the disconnected client's session was not freed"
    # Its id is gone.
    ghost = render.Session(rc, pb.OpenSessionResponse(session_id=a.session_id))
    ghost.set_view(size=(32, 32))
    with pytest.raises(grpc.RpcError) as e:
        list(ghost.frames(timeout=10))
    assert e.value.code() == grpc.StatusCode.NOT_FOUND
    # Image size limit (40000 pixels): refused with a status, the session stays usable.
    b.set_view(size=(400, 400))
    with pytest.raises(grpc.RpcError) as e:
        list(b.frames(timeout=10))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "exceeds" in e.value.details()
    b2 = render.Session(rc, pb.OpenSessionResponse(session_id=b.session_id))
    b2.set_view(size=(100, 100))
    b2.end_stream()
    assert list(b2.frames(timeout=20))[-1].converged
    for s in (b, c):
        s.close()
    rc.close()
    assert rn.alive()


def test_bad_requests(node, stores):
    bs, rn, rc = node
    for vid in ("nope", "../ct_a", ""):
        with pytest.raises(grpc.RpcError) as e:
            rc.open_session(vid)
        assert e.value.code() in (grpc.StatusCode.NOT_FOUND, grpc.StatusCode.INVALID_ARGUMENT)
        with pytest.raises(grpc.RpcError) as e:
            rc.render_image(vid, size=(32, 32))
        assert e.value.code() in (grpc.StatusCode.NOT_FOUND, grpc.StatusCode.INVALID_ARGUMENT)
    # Interact: unknown session, missing session id.
    for sid in ("0123456789abcdef0123456789abcdef", ""):
        ghost = render.Session(rc, pb.OpenSessionResponse(session_id=sid))
        ghost.send_raw(pb.ViewUpdate(session_id=sid, width=32, height=32))
        with pytest.raises(grpc.RpcError) as e:
            list(ghost.frames(timeout=10))
        assert e.value.code() in (grpc.StatusCode.NOT_FOUND, grpc.StatusCode.INVALID_ARGUMENT)
    # Malformed views, each on a fresh stream of one session.
    s = rc.open_session("ct_a")
    bad = [
        pb.ViewUpdate(width=100000, height=100000),
        pb.ViewUpdate(width=32, height=32, mode=77),
        pb.ViewUpdate(width=32, height=32, named_view="sideways"),
        pb.ViewUpdate(width=32, height=32, transfer_function=pb.TransferFunction(preset="nope")),
        pb.ViewUpdate(width=32, height=32, camera=pb.Camera(fov_y_deg=30)),  # eye == center
        pb.ViewUpdate(width=32, height=32, window=pb.WindowLevel(center=0, width=-5)),
        pb.ViewUpdate(width=32, height=32, jpeg_quality=1000),
        pb.ViewUpdate(width=32, height=32, transfer_function=pb.TransferFunction(
            points=[pb.TransferPoint(value=5, a=0.5), pb.TransferPoint(value=1, a=0.5)])),
    ]
    for u in bad:
        st = render.Session(rc, s.info)
        u.session_id = s.session_id
        st.send_raw(u)
        with pytest.raises(grpc.RpcError) as e:
            list(st.frames(timeout=10))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, u
    # RenderImage: JPEG refused, a too-large image refused, unimplemented formats say so.
    with pytest.raises(grpc.RpcError) as e:
        rc.render_image("ct_a", size=(32, 32), encoding=pb.IMAGE_ENCODING_JPEG)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(grpc.RpcError) as e:
        rc.render_image("ct_a", size=(8192, 8192))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    # Value formats: only MIP, MinIP and slice views have values; floats need RAW.
    for kw in (dict(pixel_format="gray16"), dict(pixel_format="gray16", mode="dvr"),
               dict(pixel_format="float32", mode="iso"),
               dict(pixel_format="float32", mode="mip", encoding="png"),
               dict(pixel_format="gray16", mode="mip", encoding="jpeg")):
        with pytest.raises(grpc.RpcError) as e:
            rc.render_image("ct_a", size=(32, 32), **kw)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, kw
    # Garbage bytes instead of a message.
    for method in ("OpenSession", "RenderImage", "CloseSession"):
        call = rc.channel.unary_unary(f"/gvx.render.v1.Render/{method}",
                                      request_serializer=lambda b: b,
                                      response_deserializer=lambda b: b)
        with pytest.raises(grpc.RpcError) as e:
            call(b"\xff\xff\xff\xff\x0f garbage \x00\x01", timeout=10)
        assert e.value.code() != grpc.StatusCode.OK
    stream = rc.channel.stream_stream("/gvx.render.v1.Render/Interact",
                                      request_serializer=lambda b: b,
                                      response_deserializer=lambda b: b)
    # gRPC C++'s sync stream reports an unparsable message as the end of the stream: the node
    # sends nothing and ends the call (or fails it); it never renders garbage.
    try:
        assert list(stream(iter([b"\x0a\xff\xff\xff\xff\xff"]), timeout=10)) == []
    except grpc.RpcError as err:
        assert err.code() != grpc.StatusCode.OK
    # CloseSession is idempotent; the node survived all of it.
    rc.stub.CloseSession(pb.CloseSessionRequest(session_id=s.session_id), timeout=10)
    rc.stub.CloseSession(pb.CloseSessionRequest(session_id=s.session_id), timeout=10)
    assert rn.alive()
    rgba, _ = rc.render_image("ct_a", size=(32, 32))
    assert rgba.shape == (32, 32, 4)


@pytest.mark.parametrize("args", [
    ["--listen", "0.0.0.0:0"],
    ["--listen", "[::]:0"],
    ["--require-auth"],
    ["--require-auth", "--token-file", "TOKEN"],
    ["--listen", "0.0.0.0:0", "--tls-cert", "CERT", "--tls-key", "KEY"],
])
def test_refuses_insecure_exposure(stores, procs, tmp_path, args):
    brickstore, node = procs
    tok = tmp_path / "token"
    tok.write_text(TOKEN + "\n")
    cert, key = self_signed(tmp_path)
    args = [{"TOKEN": str(tok), "CERT": str(cert), "KEY": str(key)}.get(a, a) for a in args]
    rn = node("127.0.0.1:1", *args, expect_start=False)
    assert rn.wait(timeout=10) == 2
    err = rn.stderr()
    assert "refusing" in err and "TLS" in err and TOKEN not in err


@pytest.mark.parametrize("listen", ["127.0.0.1:99999", "[::1]:65536", "127.0.0.1", "127.0.0.1:",
                                    "127.0.0.1: 80"])
def test_a_listen_address_without_a_valid_port_is_refused(procs, listen):
    """A --listen whose port is missing or out of range is a usage error (exit 2, saying so):
    gRPC itself listened on 99999 mod 65536 = 34463, or on 443 for an address without a port,
    and the node printed "listening on 127.0.0.1:99999 port 34463"."""
    brickstore, node = procs
    rn = node("127.0.0.1:1", "--listen", listen, expect_start=False)
    assert rn.wait(timeout=10) == 2
    assert "--listen" in rn.stderr() and "[0, 65535]" in rn.stderr(), rn.stderr()
    assert "listening" not in rn.stderr()


def test_servers_on_unix_sockets_name_the_socket_in_their_listening_line(stores, tmp_path):
    """With --listen unix:PATH both servers' listening lines said "port 1" (what gRPC reports
    for a unix socket), which a script took for TCP port 1. Each now names the socket's path,
    absolute (a relative PATH is taken in the server's working folder, as gRPC binds it), and
    clients reach both servers through the paths printed; the TCP line keeps its form."""
    # A short folder: a unix socket's path holds at most 107 bytes, pytest's tmp_path may not.
    short = Path(tempfile.mkdtemp(prefix="gvx-unix-", dir="/tmp"))
    started = []
    try:
        bs = Proc([tool("gvx-brickstore"), "--root", stores, "--listen", f"unix:{short}/bs.sock"],
                  tmp_path / "bs.log")
        started.append(bs)
        rn = Proc([tool("gvx-render"), "--brickstore", f"unix:{short}/bs.sock", "--device", "cpu",
                   "--listen", "unix:rn.sock"], tmp_path / "rn.log", cwd=short)
        started.append(rn)
        tcp = Proc([tool("gvx-render"), "--brickstore", bs.addr, "--device", "cpu",
                    "--listen", "127.0.0.1:0"], tmp_path / "tcp.log")
        started.append(tcp)
        assert (bs.socket, rn.socket) == (f"{short}/bs.sock", f"{short}/rn.sock")
        at = re.escape(str(short))
        assert re.search(rf"^gvx-brickstore: listening on unix socket {at}/bs\.sock "
                         rf"\(plaintext\), 3 volumes", bs.stderr(), re.M), bs.stderr()
        assert re.search(rf"^gvx-render: listening on unix socket {at}/rn\.sock "
                         rf"\(plaintext\), device ", rn.stderr(), re.M), rn.stderr()
        for p in started[:2]:
            assert " port " not in p.stderr(), p.stderr()
        assert re.search(rf"^gvx-render: listening on 127\.0\.0\.1:0 port {tcp.port} "
                         rf"\(plaintext\), device ", tcp.stderr(), re.M), tcp.stderr()
        for node_proc in (rn, tcp):
            rc = render.connect(node_proc.addr, timeout=30)
            try:
                assert [v.volume_id for v in rc.list_volumes()] == ["ct_a", "ct_b", "ct_c"]
                assert rc.render_image("ct_b", size=(32, 32))[0].shape == (32, 32, 4)
            finally:
                rc.close()
    finally:
        for p in reversed(started):
            p.stop()
        shutil.rmtree(short, ignore_errors=True)


@pytest.mark.parametrize("server", ["gvx-brickstore", "gvx-render"])
@pytest.mark.parametrize("listen, why", [
    ("unix:", "names no path"),
    ("unix-abstract:", "names no path"),
    ("unix://host/x.sock", "host"),
    ("unix:/tmp/gvx%41.sock", "'%'"),
    ("unix:/tmp/gvx.sock?x", "'?'"),
    ("unix:/tmp/" + "s" * 120 + ".sock", "at most 107 bytes"),
])
def test_a_unix_listen_address_the_line_could_not_name_is_refused(stores, tmp_path, server,
                                                                   listen, why):
    """A unix address whose socket the listening line could not name as gRPC binds it is a
    usage error (exit 2, saying why) of both servers: gRPC reads "unix:PATH" as a URI (it would
    bind /tmp/gvxA.sock for "unix:/tmp/gvx%41.sock", and drop "?x"), and a path too long for a
    unix socket address, or none, could not be listened on at all."""
    argv = ([tool("gvx-brickstore"), "--root", stores] if server == "gvx-brickstore" else
            [tool("gvx-render"), "--brickstore", "127.0.0.1:1", "--device", "cpu"])
    p = Proc(argv + ["--listen", listen], tmp_path / "s.log", expect_start=False)
    try:
        assert p.wait(timeout=10) == 2
    finally:
        p.stop()
    err = p.stderr()
    assert "--listen" in err and why in err and "listening" not in err, err


@pytest.mark.parametrize("server, args, want", [
    ("gvx-render", ["--settle-ms", ""], "an integer in [0, 10000]"),
    ("gvx-render", ["--settle-ms", "-0"], "an integer in [0, 10000]"),
    ("gvx-render", ["--max-sessions", " 4"], "an integer in [1, 4096]"),
    ("gvx-render", ["--session-idle-s", "+60"], "an integer in [1, 604800]"),
    ("gvx-render", ["--max-index-mb", "0"], "an integer in [1, 1048576]"),
    ("gvx-render", ["--max-index-mb", "1048577"], "an integer in [1, 1048576]"),
    # The float flags took whatever strtod takes: leading spaces, hexadecimal, inf and nan.
    ("gvx-render", ["--cache-gb", " 5"], "a number in (0, 4096]"),
    ("gvx-render", ["--cache-gb", "0x10"], "a number in (0, 4096]"),
    ("gvx-render", ["--cache-gb", "inf"], "a number in (0, 4096]"),
    ("gvx-render", ["--cache-gb", "1e300"], "a number in (0, 4096]"),
    ("gvx-render", ["--cache-gb", ""], "a number in (0, 4096]"),
    ("gvx-render", ["--cache-gb", "0"], "a number in (0, 4096]"),
    ("gvx-render", ["--host-cache-gb", " 2"], "a number in [0, 65536]"),
    ("gvx-render", ["--host-cache-gb", "0x10"], "a number in [0, 65536]"),
    ("gvx-render", ["--host-cache-gb", "nan"], "a number in [0, 65536]"),
    ("gvx-render", ["--host-cache-gb", "1e300"], "a number in [0, 65536]"),
    ("gvx-render", ["--host-cache-gb", "-1"], "a number in [0, 65536]"),
    # gvx-brickstore's integer flags took what strtoul takes.
    ("gvx-brickstore", ["--max-streams", " 4"], "an integer in [1, 4096]"),
    ("gvx-brickstore", ["--max-streams", "+4"], "an integer in [1, 4096]"),
    ("gvx-brickstore", ["--rescan-seconds", ""], "an integer in [1, 86400]"),
    ("gvx-brickstore", ["--read-threads", "0x10"], "an integer in [1, 1024]"),
])
def test_a_number_flag_wants_digits(procs, tmp_path, server, args, want):
    """An empty value (a shell variable that was not set) is a usage error, not 0; so is one
    out of the flag's range, and one that strtod or strtoul would read but is no plain decimal
    number (" 5", "0x10", "inf"): exit 2, naming the flag and the value as given."""
    brickstore, node = procs
    if server == "gvx-render":
        p = node("127.0.0.1:1", *args, expect_start=False)
    else:
        p = brickstore(tmp_path, 0, *args, expect_start=False)
    assert p.wait(timeout=10) == 2
    assert f"{server}: {args[0]} wants {want}, not '{args[1]}'" in p.stderr(), p.stderr()


def test_tls_and_token(stores, procs, tmp_path):
    brickstore, node = procs
    bs = brickstore(stores)
    cert, key = self_signed(tmp_path)
    tok = tmp_path / "token"
    tok.write_text(TOKEN + "\n")
    rn = node(bs.addr, "--require-auth", "--tls-cert", cert, "--tls-key", key, "--token-file", tok,
              "--log-requests")
    assert "TLS" in rn.stderr() and "bearer token required" in rn.stderr()
    for token in (None, "wrong-token-0123456789", TOKEN[:-1], TOKEN + "x"):
        c = render.connect(rn.addr, token=token, tls_ca=str(cert), timeout=10)
        for call in (c.list_volumes, lambda: c.open_session("ct_a"),
                     lambda: c.render_image("ct_a", size=(32, 32))):
            with pytest.raises(grpc.RpcError) as e:
                call()
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        ghost = render.Session(c, pb.OpenSessionResponse(session_id="x"))
        ghost.set_view(size=(32, 32))
        with pytest.raises(grpc.RpcError) as e:
            list(ghost.frames(timeout=10))
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        c.close()
    c = render.connect(rn.addr, token=TOKEN, tls_ca=str(cert), timeout=30)
    assert_serves_the_three_volumes(c)
    # A plaintext client cannot talk to the TLS port.
    p = render.connect(rn.addr, token=TOKEN, timeout=3)
    with pytest.raises(grpc.RpcError) as e:
        p.list_volumes()
    assert e.value.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
    p.close()
    rn.stop()
    log = rn.stderr()
    assert "session opened on ct_b" in log
    assert TOKEN not in log and TOKEN[:12] not in log


def test_insecure_flag_is_explicit(stores, procs):
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--require-auth", "--insecure")
    assert "WARNING: --insecure" in rn.stderr()
    c = render.connect(rn.addr, timeout=10)
    assert len(c.list_volumes()) == 3
    c.close()


def test_brickstore_down_at_start(stores, procs):
    brickstore, node = procs
    port = free_port()
    rn = node(f"127.0.0.1:{port}")
    assert "unreachable" in rn.stderr()
    c = render.connect(rn.addr, timeout=10)
    with pytest.raises(grpc.RpcError) as e:
        c.open_session("ct_a")
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    with pytest.raises(grpc.RpcError) as e:
        c.list_volumes()
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    brickstore(stores, port)
    deadline = time.monotonic() + 15
    while True:
        try:
            vols = c.list_volumes()
            break
        except grpc.RpcError:
            assert time.monotonic() < deadline
            time.sleep(0.2)
    assert len(vols) == 3
    rgba, _ = c.render_image("ct_a", size=(32, 32))
    assert rgba.shape == (32, 32, 4)
    c.close()


# --- value images (RenderImage GRAY16 / GRAY_FLOAT32) ------------------------------------------

VALUE_DIMS = (40, 35, 30)  # x, y, z; y odd, so the centre plane passes through voxel centres
VALUE_ORIGIN = (-19.5, -17.0, 3.25)


def value_volume(dtype, seed):
    """Structured test data [z, y, x]: smooth waves, a bright ball, a dark box and noise."""
    rng = np.random.default_rng(seed)
    x, y, z = VALUE_DIMS
    zz, yy, xx = np.meshgrid(np.arange(z), np.arange(y), np.arange(x), indexing="ij")
    v = 900 + 400 * np.sin(xx / 5.0) * np.cos(yy / 7.0) + 30 * zz
    v += 2500 * (((xx - 25) ** 2 + (yy - 12) ** 2 + (zz - 18) ** 2) < 36)
    v[4:9, 20:30, 5:15] = 40
    v += rng.integers(0, 200, size=v.shape)
    if dtype == "int16":
        v -= 1500  # negative values, as HU stored directly
    return v.astype(dtype)


@pytest.fixture(scope="module")
def value_stores(tmp_path_factory):
    """A uint16 and an int16 store (1 mm isotropic, so orthographic pixels of 1 mm fall on voxel
    centres), made from known arrays through gvx-prefilter."""
    import json

    work = tmp_path_factory.mktemp("values")
    root = work / "root"
    root.mkdir()
    for name, dtype, seed in (("val_u16", "uint16", 5), ("val_i16", "int16", 6)):
        raw = work / f"{name}.raw"
        value_volume(dtype, seed).astype("<" + np.dtype(dtype).str[1:]).tofile(raw)
        (work / f"{name}.json").write_text(json.dumps({
            "dims": list(VALUE_DIMS), "dtype": dtype, "spacing": [1, 1, 1],
            "origin": list(VALUE_ORIGIN), "modality": "CT",
            "rescale": {"slope": 1, "intercept": -1024 if dtype == "uint16" else 0}}))
        run([tool("gvx-prefilter"), raw, "-o", root / f"{name}.gvx", "--brick", 16, "--codec",
             "zstd", "--quiet"])
    return root


@pytest.fixture
def value_node(value_stores, procs):
    brickstore, node = procs
    bs = brickstore(value_stores)
    rn = node(bs.addr)
    rc = render.connect(rn.addr, timeout=30)
    yield rn, rc
    rc.close()


MARGIN = 2  # pixels of empty border around the volume in the value views


def aligned_view(mode, **kw):
    """An anterior orthographic view (looking along +y, LPS) with one pixel per voxel, pixel
    centres on voxel centres, and a MARGIN-pixel empty border: image column c is voxel
    x = c - MARGIN, row r is z = dims_z - 1 - (r - MARGIN) (superior at the top)."""
    x, y, z = VALUE_DIMS
    c = [VALUE_ORIGIN[i] + (VALUE_DIMS[i] - 1) / 2 for i in range(3)]
    cam = [c[0], c[1] - 200, c[2], *c, 0, 0, 1]
    return render.make_view(size=(x + 2 * MARGIN, z + 2 * MARGIN), camera=cam,
                            ortho_height=z + 2 * MARGIN, mode=mode, quality=2.0, **kw)


def as_image(proj_zx):
    """A [z, x] projection in image orientation, with the empty border."""
    return np.pad(proj_zx[::-1, :], MARGIN)


def inside():
    m = np.zeros((VALUE_DIMS[2] + 2 * MARGIN, VALUE_DIMS[0] + 2 * MARGIN), bool)
    m[MARGIN:-MARGIN, MARGIN:-MARGIN] = True
    return m


def slab_samples(vol, y_lo, y_hi):
    """What the ray marcher samples along y in [y_lo, y_hi) (continuous voxel coordinates,
    voxel j's centre at j + 0.5): every half voxel from y_lo, linearly interpolated between
    the two nearest voxel centres along y, edges clamped (the store's apron rule)."""
    ys = np.arange(y_lo, y_hi - 1e-9, 0.5)
    f = ys - 0.5
    i0 = np.floor(f).astype(int)
    a = (f - i0)[None, :, None]
    n = vol.shape[1]
    lo = vol[:, np.clip(i0, 0, n - 1), :].astype(np.float64)
    hi = vol[:, np.clip(i0 + 1, 0, n - 1), :].astype(np.float64)
    return lo * (1 - a) + hi * a  # [z, sample, x]


def test_value_images_mip_minip_match_numpy(value_node, value_stores):
    """GRAY16 and GRAY_FLOAT32 MIP/MinIP of a voxel-aligned orthographic view equal numpy's
    max/min over y of level 0 as read by the independent reader (gvx_client.store). Exact for
    GRAY16: the samples fall on voxel centres (exact values) and half-way between them
    (averages, never beyond the pair's max/min), so the extreme sample is a voxel value; the
    float path may differ from it by float rounding of the 16-bit texel normalisation only."""
    from gvx_client.store import Store

    rn, rc = value_node
    ins = inside()
    for vid in ("val_u16", "val_i16"):
        st = Store(str(value_stores / f"{vid}.gvx"))
        vol = st.level_array(0)
        np.testing.assert_array_equal(vol, value_volume(str(st.dtype), 5 if vid == "val_u16" else 6))
        for mode, proj in (("mip", vol.max(axis=1)), ("minip", vol.min(axis=1))):
            want = as_image(proj.astype(np.float64))
            f16 = rc.render_image_frame(vid, aligned_view(mode, depth=True), pixel_format="gray16")
            assert f16.converged and f16.value.dtype == np.uint16
            assert f16.value.shape == want.shape
            assert np.array_equal(np.isfinite(f16.depth), ins)
            m = f16.message
            assert m.pixel_format == pb.PIXEL_FORMAT_GRAY16 and m.encoding == pb.IMAGE_ENCODING_PNG
            assert (m.value_slope, m.value_intercept) == ((1, 0) if vid == "val_u16" else (1, -32768))
            assert (m.rescale_slope, m.rescale_intercept) == ((1, -1024) if vid == "val_u16" else (1, 0))
            np.testing.assert_array_equal(f16.stored()[ins], want[ins])
            assert np.isnan(f16.stored()[~ins]).all() and (f16.value[~ins] == 0).all()
            np.testing.assert_array_equal(f16.modality()[ins], want[ins] + m.rescale_intercept)
            # RAW GRAY16 carries the same pixels as the 16-bit PNG.
            raw = rc.render_image_frame(vid, aligned_view(mode), pixel_format="gray16",
                                        encoding="raw")
            assert raw.message.encoding == pb.IMAGE_ENCODING_RAW
            np.testing.assert_array_equal(raw.value, f16.value)
            # GRAY_FLOAT32 (RAW by default): stored units, NaN where nothing was hit.
            v32, depth = rc.render_image(vid, aligned_view(mode), pixel_format="float32")
            assert v32.dtype == np.float32 and depth is None
            assert np.isnan(v32[~ins]).all() and np.isfinite(v32[ins]).all()
            np.testing.assert_allclose(v32[ins], want[ins], rtol=0, atol=0.05)
            assert np.ptp(want[ins]) > 1000  # a real image, not a constant


def test_value_images_slice_and_slab(value_node, value_stores):
    """SLICE through the volume's centre plane (voxel row y = 17) and 8 mm slabs around it,
    compared with a numpy model of the marcher's samples: the thin slice is voxel row 17,
    exactly; a slab takes the half-voxel samples in [13.5, 21.5) (continuous voxel
    coordinates, voxel j's centre at j + 0.5), the last of which lies half-way between voxels
    20 and 21, so its MIP/MinIP may be such a mean and its average is the mean of the
    interpolated samples. GRAY_FLOAT32 agrees with the model to float rounding (0.05); GRAY16
    to one unit, since a mean of two voxels can end in .5, where rounding the float result and
    the exact model may go different ways."""
    from gvx_client.store import Store

    rn, rc = value_node
    vol = Store(str(value_stores / "val_u16.gvx")).level_array(0)
    ins = inside()
    thin = rc.render_image_frame("val_u16", aligned_view("slice", depth=True), pixel_format="gray16")
    np.testing.assert_array_equal(thin.stored()[ins], as_image(vol[:, 17, :].astype(float))[ins])
    s = slab_samples(vol, 13.5, 21.5)
    assert s.shape[1] == 16
    for slab_mode, want in (("mip", s.max(axis=1)), ("minip", s.min(axis=1)), ("avg", s.mean(axis=1))):
        view = aligned_view("slice", slab=8.0, slab_mode=slab_mode)
        want = as_image(want)
        v32, _ = rc.render_image("val_u16", view, pixel_format="float32")
        np.testing.assert_allclose(v32[ins], want[ins], rtol=0, atol=0.05, err_msg=slab_mode)
        assert np.isnan(v32[~ins]).all()
        g16, _ = rc.render_image("val_u16", view, pixel_format="gray16")
        diff = np.abs(g16[ins].astype(np.float64) - np.round(want[ins]))
        assert diff.max() <= 1, slab_mode


def voxel_mm(axis, index):
    """Patient coordinate (mm) of voxel `index`'s centre along `axis` (spacing 1, no rotation)."""
    return VALUE_ORIGIN[axis] + index


def model_samples(vol, starts, end):
    """The marcher's samples along y per image column: for column x, every half voxel from
    starts[x] (continuous voxel coordinates, voxel j's centre at j + 0.5) while below `end`,
    each linearly interpolated between the two nearest voxel centres with the weight rounded
    to 1/256 as the marcher's filter does (sampler.h CellOf), edges clamped. Returns [z, k, x]
    with NaN past a column's last sample."""
    n = vol.shape[1]
    counts = [int(np.ceil((end - s0) / 0.5 - 1e-9)) for s0 in starts]
    out = np.full((vol.shape[0], max(counts), vol.shape[2]), np.nan)
    for x, (s0, k) in enumerate(zip(starts, counts)):
        s = np.clip(s0 + 0.5 * np.arange(k), 0.5, n - 0.5)
        q = np.floor((s - 0.5) * 256 + 0.5).astype(int)
        c, w = q >> 8, (q & 255) / 256.0
        w = np.where(c >= n - 1, 1.0, w)
        c = np.minimum(c, n - 2)
        lo = vol[:, c, x].astype(np.float64)
        hi = vol[:, c + 1, x].astype(np.float64)
        out[:, :k, x] = lo + w * (hi - lo)
    return out


def test_clip_box_mip_minip_match_numpy(value_node, value_stores):
    """A clip box (patient mm) on the voxel-aligned view: columns and rows outside it are empty,
    and inside it MIP/MinIP are numpy's max/min over the samples the box keeps along y (from
    the centre of voxel 9, every half voxel, to the centre of voxel 27)."""
    from gvx_client.store import Store

    rn, rc = value_node
    vol = Store(str(value_stores / "val_u16.gvx")).level_array(0)
    x0, x1, y0, y1, z0, z1 = 6, 30, 9, 27, 4, 22
    box = [voxel_mm(0, x0) - 0.25, voxel_mm(1, y0), voxel_mm(2, z0) - 0.25,
           voxel_mm(0, x1) + 0.25, voxel_mm(1, y1) + 0.25, voxel_mm(2, z1) + 0.25]
    kept = np.zeros(vol.shape[::2], bool)  # [z, x]
    kept[z0:z1 + 1, x0:x1 + 1] = True
    kept = np.pad(kept[::-1, :], MARGIN)
    s = model_samples(vol, [y0 + 0.5] * vol.shape[2], y1 + 0.75)
    assert s.shape[1] == 37 and not np.isnan(s).any()
    for mode, want in (("mip", s.max(axis=1)), ("minip", s.min(axis=1))):
        v32, _ = rc.render_image("val_u16", aligned_view(mode, clip_box=box), pixel_format="float32")
        assert np.isnan(v32[~kept]).all(), mode
        np.testing.assert_allclose(v32[kept], as_image(want)[kept], rtol=0, atol=0.05, err_msg=mode)
        full, _ = rc.render_image("val_u16", aligned_view(mode), pixel_format="float32")
        assert (v32[kept] != full[kept]).mean() > 0.2, mode  # the box changes the projection


def test_oblique_clip_plane_mip_matches_numpy(value_node, value_stores):
    """An oblique clip plane x + 2y >= 1 (mm, normal not of unit length): each column's samples
    start on the plane, at a quarter-voxel position that moves with x, and MIP equals numpy's
    max over the model of those samples; the opposite half-space takes the samples before it."""
    from gvx_client.store import Store

    rn, rc = value_node
    vol = Store(str(value_stores / "val_u16.gvx")).level_array(0)
    nx, ny, nz = VALUE_DIMS
    # Column i (x = VALUE_ORIGIN[0] + i) keeps y >= (1 - x) / 2, continuous y = that - origin + 0.5.
    starts = [(1 - voxel_mm(0, i)) / 2 - VALUE_ORIGIN[1] + 0.5 for i in range(nx)]
    assert 0 < min(starts) and max(starts) < ny
    ins = inside()
    want = as_image(np.nanmax(model_samples(vol, starts, ny), axis=1))
    v32, _ = rc.render_image("val_u16", aligned_view("mip", clip_plane=[1, 2, 0, 1]),
                             pixel_format="float32")
    assert np.isnan(v32[~ins]).all()
    np.testing.assert_allclose(v32[ins], want[ins], rtol=0, atol=0.05)
    # The other side, y < (1 - x) / 2: from the volume's face to the plane.
    before = []
    for i, s0 in enumerate(starts):
        k = int(np.ceil(s0 / 0.5 - 1e-9))  # samples at 0, 0.5, ... below s0
        col = model_samples(vol[:, :, i:i + 1], [0.0], s0)[:, :k, 0]
        before.append(np.nanmax(col, axis=1))
    want_b = as_image(np.stack(before, axis=1))
    v32b, _ = rc.render_image("val_u16", aligned_view("mip", clip_plane=[-1, -2, 0, -1]),
                              pixel_format="float32")
    np.testing.assert_allclose(v32b[ins], want_b[ins], rtol=0, atol=0.05)


def test_near_and_far_planes_mip_match_numpy(value_node, value_stores):
    """The camera's near and far planes on the orthographic aligned view (the eye plane at
    y = -200 mm): near 192 mm and far 210.25 mm keep the samples from the centre of voxel row
    y = 9 to that of row 27, as the clip box test does, for every column."""
    from gvx_client.store import Store

    rn, rc = value_node
    vol = Store(str(value_stores / "val_u16.gvx")).level_array(0)
    ins = inside()
    eye_y = VALUE_ORIGIN[1] + (VALUE_DIMS[1] - 1) / 2 - 200
    near, far = voxel_mm(1, 9) - eye_y, voxel_mm(1, 27) + 0.25 - eye_y
    assert (near, far) == (192.0, 210.25)
    s = model_samples(vol, [9.5] * vol.shape[2], 27.75)
    for mode, want in (("mip", s.max(axis=1)), ("minip", s.min(axis=1))):
        v32, _ = rc.render_image("val_u16", aligned_view(mode, near=near, far=far),
                                 pixel_format="float32")
        assert np.isnan(v32[~ins]).all(), mode
        np.testing.assert_allclose(v32[ins], as_image(want)[ins], rtol=0, atol=0.05, err_msg=mode)
    # Everything beyond the far plane: nothing drawn.
    v32, _ = rc.render_image("val_u16", aligned_view("mip", far=150.0), pixel_format="float32")
    assert np.isnan(v32).all()


def trilinear_model(vol, pts):
    """The marcher's filter at continuous voxel coordinates pts [..., 3] (x, y, z; voxel i's
    centre at i + 0.5): per axis the cell and the weight rounded to 1/256 (sampler.h CellOf),
    edges clamped; x first, then y, then z, as the marcher blends."""
    cells, weights = [], []
    for a, n in enumerate(vol.shape[::-1]):  # x, y, z sizes
        x = np.clip(pts[..., a], 0.5, n - 0.5)
        q = np.floor((x - 0.5) * 256 + 0.5).astype(int)
        i, w = q >> 8, (q & 255) / 256.0
        w = np.where(i > n - 2, 1.0, w)
        cells.append(np.minimum(i, n - 2))
        weights.append(w)
    (ix, iy, iz), (wx, wy, wz) = cells, weights
    v = vol.astype(np.float64)
    def at(dz, dy, dx):
        return v[iz + dz, iy + dy, ix + dx]
    c00 = at(0, 0, 0) + wx * (at(0, 0, 1) - at(0, 0, 0))
    c10 = at(0, 1, 0) + wx * (at(0, 1, 1) - at(0, 1, 0))
    c01 = at(1, 0, 0) + wx * (at(1, 0, 1) - at(1, 0, 0))
    c11 = at(1, 1, 0) + wx * (at(1, 1, 1) - at(1, 1, 0))
    c0, c1 = c00 + wy * (c10 - c00), c01 + wy * (c11 - c01)
    return c0 + wz * (c1 - c0)


def oblique_frame():
    """The oblique MPR tests' look-at point (off the volume's centre) and unit view basis."""
    c = np.array([VALUE_ORIGIN[i] + (VALUE_DIMS[i] - 1) / 2 for i in range(3)]) + [1.3, -0.7, 0.9]
    fwd = np.array([0.35, 1.0, -0.45])
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    return c, fwd, right, np.cross(right, fwd)


def value_voxel(p):
    """Patient mm to val_u16's continuous voxel coordinates (spacing 1, identity direction)."""
    return p - np.array(VALUE_ORIGIN) + 0.5


def assert_mpr_matches(rc, vol, pc, view):
    """A thin MPR `view` of val_u16 as GRAY_FLOAT32 against the marcher's filter at each pixel's
    plane point `pc` ([h, w, 3] continuous voxel coordinates): pixels whose point lies outside
    the volume show nothing, the others the model's value (a handful may take the neighbouring
    1/256 weight where float rounding lands on a rounding edge)."""
    dims = np.array(VALUE_DIMS, float)
    margin = np.all((pc > 0.02) & (pc < dims - 0.02), axis=-1)
    out_margin = ~np.all((pc > -0.02) & (pc < dims + 0.02), axis=-1)
    assert margin.mean() > 0.3 and out_margin.mean() > 0.05
    want = trilinear_model(vol, pc)
    v32, _ = rc.render_image("val_u16", view, pixel_format="float32")
    assert np.isnan(v32[out_margin]).all()
    err = np.abs(v32[margin] - want[margin])
    assert (err <= 0.05).mean() >= 0.99 and err.max() <= 0.01 * np.ptp(vol), err.max()


def test_oblique_mpr_and_slab_match_numpy(value_node, value_stores):
    """An oblique MPR plane (orthographic, through the volume's centre) and a 6 mm MIP/average
    slab around it, as GRAY_FLOAT32 against a numpy model: the plane's points (and for the slab,
    the points every half millimetre along the view direction from the slab's near face)
    taken to voxel coordinates and filtered as the marcher does. Pixels whose plane point lies
    outside the volume show nothing. A handful of pixels may take the neighbouring 1/256 weight
    where float rounding of the coordinate lands on a rounding edge."""
    from gvx_client.store import Store

    rn, rc = value_node
    vol = Store(str(value_stores / "val_u16.gvx")).level_array(0)
    dims = np.array(VALUE_DIMS, float)
    w, h, height_mm = 64, 56, 44.0
    c, fwd, right, up = oblique_frame()
    eye = c - 150 * fwd
    px = (2 * (np.arange(w) + 0.5) / w - 1) * (height_mm / 2) * w / h
    py = (1 - 2 * (np.arange(h) + 0.5) / h) * (height_mm / 2)
    plane = c + right * px[None, :, None] + up * py[:, None, None]  # [h, w, 3] patient mm

    cam = [*eye, *c, 0, 0, 1]
    assert_mpr_matches(rc, vol, value_voxel(plane), render.make_view(
        size=(w, h), camera=cam, ortho_height=height_mm, mode="slice", quality=2.0))
    # The slab: samples from the near face, every half millimetre, while before the far face.
    half = 3.0
    ts = np.arange(-half, half - 1e-6, 0.5)
    pts = value_voxel(plane[:, :, None, :] + fwd * ts[None, None, :, None])  # [h, w, k, 3]
    full = np.all((pts > 0.02) & (pts < dims - 0.02), axis=(2, 3))  # the whole slab inside
    assert full.mean() > 0.2
    vals = trilinear_model(vol, pts[full])  # [pixels, samples]
    for slab_mode, model in (("mip", vals.max(axis=1)), ("avg", vals.mean(axis=1))):
        v32, _ = rc.render_image("val_u16", render.make_view(
            size=(w, h), camera=cam, ortho_height=height_mm, mode="slice", slab=2 * half,
            slab_mode=slab_mode, quality=2.0), pixel_format="float32")
        err = np.abs(v32[full] - model)
        assert (err <= 0.05).mean() >= 0.99 and err.max() <= 0.01 * np.ptp(vol), (slab_mode, err.max())


def test_perspective_mpr_is_a_plane(value_node, value_stores):
    """An MPR through a perspective camera is still the plane through the look-at point at right
    angles to the view direction (not the sphere of points at the focal distance from the eye):
    each pixel shows the point where its ray meets that plane, and a 6 mm slab takes its ray's
    samples between the slab's two faces, every half millimetre along the ray from the near face.
    Same tolerance as the orthographic test above; at the image's corners the focal sphere lies
    more than 5 mm behind the plane."""
    from gvx_client.store import Store

    rn, rc = value_node
    vol = Store(str(value_stores / "val_u16.gvx")).level_array(0)
    dims = np.array(VALUE_DIMS, float)
    w, h, fov = 64, 56, 30.0
    c, fwd, right, up = oblique_frame()
    focal = 90.0
    eye = c - focal * fwd
    tan = np.tan(np.radians(fov) / 2)
    nx = (2 * (np.arange(w) + 0.5) / w - 1) * tan * w / h
    ny = (1 - 2 * (np.arange(h) + 0.5) / h) * tan
    d = fwd + right * nx[None, :, None] + up * ny[:, None, None]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)  # [h, w, 3] unit ray directions
    cos = d @ fwd  # [h, w]
    assert focal * (1 - cos.min()) > 5  # the focal sphere lies millimetres off the plane

    cam = [*eye, *c, 0, 0, 1]
    assert_mpr_matches(rc, vol, value_voxel(eye + d * (focal / cos)[..., None]), render.make_view(
        size=(w, h), camera=cam, fov=fov, mode="slice", quality=2.0))
    half = 3.0
    t0, t1 = (focal - half) / cos, (focal + half) / cos  # [h, w] along each ray
    k = int(np.ceil((t1 - t0).max() / 0.5)) + 1
    ts = t0[..., None] + 0.5 * np.arange(k)  # [h, w, k]
    keep = ts < t1[..., None] - 1e-6
    pts = value_voxel(eye + d[:, :, None, :] * ts[..., None])  # [h, w, k, 3]
    inside = np.all((pts > 0.02) & (pts < dims - 0.02), axis=-1) | ~keep
    full = np.all(inside, axis=2)  # every sample of the slab inside the volume
    assert full.mean() > 0.2
    vals = trilinear_model(vol, np.where(keep[..., None], pts, value_voxel(c)))[full]
    kf = keep[full]
    for slab_mode, model in (("mip", np.where(kf, vals, -np.inf).max(axis=1)),
                             ("avg", np.where(kf, vals, 0).sum(axis=1) / kf.sum(axis=1))):
        v32, _ = rc.render_image("val_u16", render.make_view(
            size=(w, h), camera=cam, fov=fov, mode="slice", slab=2 * half, slab_mode=slab_mode,
            quality=2.0), pixel_format="float32")
        err = np.abs(v32[full] - model)
        assert (err <= 0.05).mean() >= 0.99 and err.max() <= 0.01 * np.ptp(vol), (slab_mode, err.max())


def test_bad_clip_requests_are_refused(value_node):
    rn, rc = value_node
    import grpc

    for kw, what in (({"clip_plane": [0, 0, 0, 1]}, "clip"),
                     ({"clip_box": [0, 0, 0, 1, 1, float("nan")]}, "clip"),
                     ({"near": -1.0}, "near_mm"), ({"near": 50.0, "far": 40.0}, "far_mm"),
                     ({"far": float("inf")}, "far_mm")):
        with pytest.raises(grpc.RpcError) as e:
            rc.render_image("val_u16", aligned_view("mip", **kw), pixel_format="float32")
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, kw
        assert what in e.value.details(), kw
    # One clip plane at most (render.proto, ViewUpdate.clip_planes).
    two = aligned_view("mip", clip_plane=[0, 0, 1, 10])
    two.clip_planes.add().CopyFrom(two.clip_planes[0])
    with pytest.raises(grpc.RpcError) as e:
        rc.render_image("val_u16", two, pixel_format="float32")
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "one clip plane" in e.value.details()


def test_degenerate_cameras_are_refused(value_node):
    """A camera that cannot make an image is INVALID_ARGUMENT with the reason (the core's
    CheckCamera, as gvx-snap), not a render that never ends."""
    rn, rc = value_node
    import grpc

    for cam, what in (([0, 0, 0, 0, 0, 0, 0, 0, 1], "eye equals"),
                      ([0, -200, 0, 0, 0, 0, 0, 1, 0], "parallel to the view"),
                      ([0, -200, 0, 0, 0, 0, 0, 0, 0], "up is zero")):
        with pytest.raises(grpc.RpcError) as e:
            rc.render_image("val_u16", render.make_view(size=(32, 32), camera=cam, mode="mip"),
                            pixel_format="float32")
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, cam
        assert what in e.value.details(), (cam, e.value.details())


def test_snap_cli_value_formats(value_node, value_stores, tmp_path):
    """python -m gvx_client snap --format gray16 / float32 write a 16-bit PNG / .npy of the
    values with a JSON sidecar of the mapping; DVR with a value format is a usage error."""
    import json

    from gvx_client.store import Store

    rn, rc = value_node
    vol = Store(str(value_stores / "val_i16.gvx")).level_array(0)
    want = vol.max(axis=1)[::-1, :].astype(np.float64)
    x, y, z = VALUE_DIMS
    c = [VALUE_ORIGIN[i] + (VALUE_DIMS[i] - 1) / 2 for i in range(3)]
    cam = ",".join(str(v) for v in [c[0], c[1] - 200, c[2], *c, 0, 0, 1])

    def cli(out, *opts):
        return snap_cli(rn, "val_i16", out, "--size", f"{x}x{z}", "--camera", cam,
                        "--ortho-height", z, "--quality", "2", *opts)

    png = tmp_path / "mip16.png"
    r = cli(png, "--mode", "mip", "--format", "gray16")
    assert r.returncode == 0, r.stderr
    meta = json.loads(Path(str(png) + ".json").read_text())
    assert meta["value_intercept"] == -32768 and meta["units"] == "stored"
    im = Image.open(png)
    assert im.mode in ("I;16", "I") and im.size == (x, z)
    got = np.asarray(im).astype(np.float64) * meta["value_slope"] + meta["value_intercept"]
    np.testing.assert_array_equal(got, want)
    npy = tmp_path / "mip32.npy"
    r = cli(npy, "--mode", "mip", "--format", "float32")
    assert r.returncode == 0, r.stderr
    arr = np.load(npy)
    assert arr.dtype == np.float32 and arr.shape == (z, x)
    np.testing.assert_allclose(arr, want, rtol=0, atol=0.05)
    r = cli(tmp_path / "dvr.png", "--mode", "dvr", "--format", "gray16")
    assert r.returncode == 2 and "mip, minip or slice" in r.stderr


def test_node_cache_budget_over_volumes(stores, procs):
    """--cache-gb is the node's budget: at most --max-volumes volumes are loaded, each with its
    share; a volume whose sessions are all closed gives its share to the next volume; with
    every share held by open sessions, another volume is refused with RESOURCE_EXHAUSTED."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--cache-gb", "0.5", "--max-volumes", "2")
    assert "cache 0.50 GB for at most 2 volumes (0.25 GB each)" in rn.stderr()
    rc = render.connect(rn.addr, timeout=30)
    a = rc.open_session("ct_a")
    b = rc.open_session("ct_b")
    for call in (lambda: rc.open_session("ct_c"), lambda: rc.render_image("ct_c", size=(32, 32))):
        with pytest.raises(grpc.RpcError) as e:
            call()
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "--max-volumes" in e.value.details() and "2 volumes" in e.value.details()
    # A loaded volume takes more sessions and RenderImage calls.
    rgba, _ = rc.render_image("ct_a", size=(32, 32))
    assert rgba.shape == (32, 32, 4)
    a2 = rc.open_session("ct_a")
    # ct_a's sessions closed: its share goes to ct_c.
    a.close()
    a2.close()
    c = rc.open_session("ct_c")
    log = rn.stderr()
    assert "volume ct_a freed" in log
    assert re.search(r"volume ct_c loaded on .*0\.25 GB\), 2 of 2 loaded", log), log
    with pytest.raises(grpc.RpcError) as e:
        rc.open_session("ct_a")
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    # The volumes that stayed loaded still render, and converge.
    c.set_view(size=(48, 48))
    c.end_stream()
    assert list(c.frames(timeout=30))[-1].converged
    b.close()
    c.close()
    # Nothing open: any volume loads again (the least recently used idle one is freed).
    rgba, _ = rc.render_image("ct_a", size=(32, 32))
    assert rgba.shape == (32, 32, 4)
    assert rn.stderr().count("volume ct_b freed") == 1
    rc.close()
    assert rn.alive()


# --- mutual TLS ---------------------------------------------------------------------------------

def test_mutual_tls_instead_of_token(stores, procs, tmp_path):
    """--tls-client-ca: a client certificate signed by that CA is accepted without a token;
    no certificate, or one of another CA, is refused at the handshake (UNAVAILABLE). The node
    reaches a brick store that itself requires client certificates with its own
    (--brickstore-client-cert/--brickstore-client-key); without one it cannot load volumes."""
    from gvx_client import brickstore as bsc
    from gvx_client._channel import open_channel

    from conftest import Pki

    pki = Pki(tmp_path / "pki")
    brickstore, node = procs
    bs = brickstore(stores, 0, "--require-auth", "--tls-cert", pki.server_cert, "--tls-key",
                    pki.server_key, "--tls-client-ca", pki.ca)
    assert "TLS, client certificate required" in bs.stderr()
    assert "bearer token" not in bs.stderr()
    # The brick store itself: cert accepted without a token, none / a rogue one refused.
    ok = bsc.BrickStoreClient(open_channel(bs.addr, 64 << 20, str(pki.ca), None,
                                           str(pki.client_cert), str(pki.client_key)), timeout=10)
    assert [v.volume_id for v in ok.list_volumes()] == ["ct_a", "ct_b", "ct_c"]
    ok.close()
    for cert, key in ((None, None), (pki.rogue_cert, pki.rogue_key)):
        c = bsc.BrickStoreClient(open_channel(bs.addr, 64 << 20, str(pki.ca), None,
                                              cert and str(cert), key and str(key)), timeout=5)
        with pytest.raises(grpc.RpcError) as e:
            c.list_volumes()
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        c.close()

    rn = node(bs.addr, "--require-auth", "--tls-cert", pki.server_cert, "--tls-key", pki.server_key,
              "--tls-client-ca", pki.ca, "--brickstore-ca", pki.ca, "--brickstore-client-cert",
              pki.client_cert, "--brickstore-client-key", pki.client_key)
    assert "TLS, client certificate required" in rn.stderr() and "brick store connected" in rn.stderr()
    c = render.connect(rn.addr, tls_ca=str(pki.ca), tls_cert=str(pki.client_cert),
                       tls_key=str(pki.client_key), timeout=30)
    assert_serves_the_three_volumes(c)
    for cert, key in ((None, None), (pki.rogue_cert, pki.rogue_key)):
        c = render.connect(rn.addr, token=TOKEN, tls_ca=str(pki.ca), timeout=5,
                           tls_cert=cert and str(cert), tls_key=key and str(key))
        for call in (c.list_volumes, lambda: c.render_image("ct_a", size=(32, 32))):
            with pytest.raises(grpc.RpcError) as e:
                call()
            assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        c.close()
    # The CLI presents a client certificate too.
    out = tmp_path / "cli.png"
    r = snap_cli(rn, "ct_a", out, "--size", "32x32", "--tls-ca", pki.ca,
                 "--tls-client-cert", pki.client_cert, "--tls-client-key", pki.client_key)
    assert r.returncode == 0, r.stderr
    assert Image.open(out).size == (32, 32)
    # A node without a client certificate cannot load volumes from that brick store.
    rn2 = node(bs.addr, "--brickstore-ca", pki.ca)
    c = render.connect(rn2.addr, timeout=10)
    with pytest.raises(grpc.RpcError) as e:
        c.open_session("ct_a")
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    c.close()


def test_mutual_tls_and_token_both_required(stores, procs, tmp_path):
    """With --tls-client-ca and --token-file, each is required: a certificate without the token
    gets UNAUTHENTICATED, with it the call goes through; the token never enters the log."""
    from conftest import Pki

    pki = Pki(tmp_path / "pki")
    brickstore, node = procs
    bs = brickstore(stores)
    tok = tmp_path / "token"
    tok.write_text(TOKEN + "\n")
    rn = node(bs.addr, "--listen", "127.0.0.1:0", "--require-auth", "--tls-cert", pki.server_cert,
              "--tls-key", pki.server_key, "--tls-client-ca", pki.ca, "--token-file", tok)
    assert "client certificate required, bearer token required" in rn.stderr()
    kw = dict(tls_ca=str(pki.ca), tls_cert=str(pki.client_cert), tls_key=str(pki.client_key),
              timeout=10)
    c = render.connect(rn.addr, **kw)
    with pytest.raises(grpc.RpcError) as e:
        c.list_volumes()
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    c.close()
    c = render.connect(rn.addr, token=TOKEN, **kw)
    assert len(c.list_volumes()) == 3
    c.close()
    rn.stop()
    assert TOKEN not in rn.stderr()


@pytest.mark.parametrize("args,why", [
    (["--tls-client-ca", "CA"], "needs --tls-cert"),
    (["--listen", "0.0.0.0:0", "--tls-client-ca", "CA"], "needs --tls-cert"),
    (["--brickstore-client-cert", "CERT"], "go together"),
])
def test_mutual_tls_bad_flags(stores, procs, tmp_path, args, why):
    from conftest import Pki

    pki = Pki(tmp_path / "pki")
    brickstore, node = procs
    args = [{"CA": str(pki.ca), "CERT": str(pki.client_cert)}.get(a, a) for a in args]
    rn = node("127.0.0.1:1", *args, expect_start=False)
    assert rn.wait(timeout=10) == 2
    assert why in rn.stderr()


def test_host_cache_on_and_off_render_alike(stores, procs, tmp_path):
    brickstore, node = procs
    bs = brickstore(stores)
    images = []
    for args in (["--host-cache-gb", "0.25"], ["--host-cache-gb", "0"]):
        rn = node(bs.addr, *args)
        assert f"host cache {float(args[1]):.2f} GB" in rn.stderr()
        rc = render.connect(rn.addr, timeout=30)
        s = rc.open_session("ct_a")
        s.set_view(size=(64, 64), view="left", quality=2.0)
        f = stream_until_converged(s)[-1]
        assert f.converged
        images.append(rgb(f.rgba))
        s.close()
        rc.close()
    assert rms(images[0], images[1]) == 0
    bad = node(bs.addr, "--host-cache-gb", "-1", expect_start=False)
    assert bad.wait() == 2 and "--host-cache-gb" in bad.stderr()


def test_fetches_respect_the_brick_stores_max_keys(stores, procs):
    """A brick store started with a small --max-keys refuses larger FetchBricks requests whole;
    the node splits its batches to the limit the store announces (Volume.max_keys), so the view
    converges to the same image as against a store with the default limit."""
    brickstore, node = procs
    images = []
    for args in (["--max-keys", "8"], []):
        bs = brickstore(stores, 0, *args)
        rn = node(bs.addr, "--host-cache-gb", "0")
        rc = render.connect(rn.addr, timeout=30)
        f = rc.render_image_frame("ct_a", size=SIZE, view="anterior", quality=2.0, timeout_ms=20000)
        assert f.converged, args
        images.append(rgb(f.rgba))
        rc.close()
    assert rms(images[0], images[1]) == 0


def test_a_brick_store_restarted_with_a_lower_max_keys(stores, procs):
    """The brick store restarts (same address) with --max-keys 4 under a session opened when it
    took 4096: its first refusal (INVALID_ARGUMENT, "too many keys") makes the node read the
    limit again and ask in requests of at most 4 keys, with one log line, so a larger view
    converges instead of asking for the same refused batch for ever."""
    brickstore, _ = procs
    port, rn, rc, s = coarse_session_then_store_killed(stores, procs)
    brickstore(stores, port, "--max-keys", "4")
    s.set_view(size=(160, 160), view="anterior", quality=2.0)  # dozens of bricks more
    frames = stream_until_converged(s)
    assert max(f.stats.misses for f in frames) > 4, "the view needed no large request"
    log = rn.stderr()
    assert log.count("the brick store now takes at most 4 keys per FetchBricks") == 1, log
    s.close()
    rc.close()


def test_unknown_volume_frees_nothing_and_gets_its_own_error(stores, procs):
    """With every volume slot in use, an unknown or malformed volume id is answered NOT_FOUND /
    INVALID_ARGUMENT (not RESOURCE_EXHAUSTED), and with a slot free to reuse it frees no loaded
    volume: the id is checked with the brick store before anything is evicted."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--max-volumes", "1")
    rc = render.connect(rn.addr, timeout=30)
    a = rc.open_session("ct_a")  # holds the only slot
    for vid, code in (("nope", grpc.StatusCode.NOT_FOUND), ("../etc", grpc.StatusCode.INVALID_ARGUMENT),
                      ("", grpc.StatusCode.INVALID_ARGUMENT)):
        with pytest.raises(grpc.RpcError) as e:
            rc.open_session(vid)
        assert e.value.code() == code, (vid, e.value.code())
    a.close()  # ct_a stays loaded, free to be reused
    with pytest.raises(grpc.RpcError) as e:
        rc.open_session("nope")
    assert e.value.code() == grpc.StatusCode.NOT_FOUND
    assert "volume ct_a freed" not in rn.stderr()
    rgba, _ = rc.render_image("ct_a", size=(32, 32))  # still loaded and rendering
    assert rgba.shape == (32, 32, 4)


def test_a_stalled_brick_store_does_not_hold_up_loaded_volumes(stores, procs):
    """While a new volume waits on a brick store that stopped answering, a volume already loaded
    (its view's bricks resident) still renders: the order of the answers shows it, no timing.
    Its RenderImage has a 5 s deadline: the check that the store under the id is still the one
    loaded (a GetVolume) gives up on the stalled store before that, instead of after 10 s."""
    import signal

    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr)
    rc = render.connect(rn.addr, timeout=60)
    first = rc.render_image("ct_a", size=(32, 32))[0]  # loaded, its bricks resident
    done = []
    sigstop(bs)
    try:
        t = threading.Thread(target=lambda: done.append(("ct_b", _try_open(rc, "ct_b"))))
        t.start()
        time.sleep(0.5)  # let the ct_b call reach the stalled store
        again = rc.render_image("ct_a", size=(32, 32), timeout=5)[0]
        done.append(("ct_a", None))
    finally:
        os.kill(bs.proc.pid, signal.SIGCONT)
    t.join(timeout=60)
    assert [d[0] for d in done] == ["ct_a", "ct_b"], done
    np.testing.assert_array_equal(first, again)


def test_an_open_whose_client_gave_up_holds_no_session(stores, procs):
    """OpenSession on a loaded volume while the brick store is stalled: the check of its store
    waits out the caller's 1 s deadline, and the session would then be opened for a client that
    has given up (it never learns the id), holding a session slot for --session-idle-s (600 s).
    Two such calls on a node of --max-sessions 2 left it refusing every open with
    RESOURCE_EXHAUSTED for ten minutes; now each is freed at once and the node opens two."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--max-sessions", "2")
    rc = render.connect(rn.addr, timeout=60)
    rc.render_image("ct_a", size=(32, 32))  # loaded
    sigstop(bs)
    try:
        for _ in range(2):
            with pytest.raises(grpc.RpcError) as e:
                rc.stub.OpenSession(pb.OpenSessionRequest(volume_id="ct_a"), timeout=1)
            assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        # The node's handlers finish just after the client's deadline: wait for both outcomes.
        assert wait_until(lambda: len(re.findall(r"session opened on ct_a|session on ct_a closed",
                                                 rn.stderr())) >= 2, 20), rn.stderr()
    finally:
        os.kill(bs.proc.pid, signal.SIGCONT)
    sessions = [rc.open_session("ct_a") for _ in range(2)]
    for s in sessions:
        s.close()
    assert "session on ct_a closed (its client gave up" in rn.stderr()
    rc.close()


def _try_open(rc, vid):
    try:
        rc.open_session(vid).close()
        return "ok"
    except grpc.RpcError as e:
        return e.code().name


def sigstop(proc):
    """SIGSTOPs the process and waits (at most 10 s) until every thread of it has stopped: on a
    loaded machine the stop takes a moment to reach them all, and until then it might answer."""
    os.kill(proc.proc.pid, signal.SIGSTOP)
    tasks = Path(f"/proc/{proc.proc.pid}/task")
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not all(
            (t / "stat").read_text().rsplit(")", 1)[1].split()[0] in "tT" for t in tasks.iterdir()):
        time.sleep(0.01)


def short_call_answers(rc):
    """Whether a CloseSession (of no session) is answered OK within 2 s: a server thread was
    free for it."""
    try:
        rc.stub.CloseSession(pb.CloseSessionRequest(session_id="0" * 32), timeout=2)
        return True
    except grpc.RpcError:
        return False


def test_opens_on_a_stalled_brick_store_end_with_their_callers(stores, procs):
    """OpenSession calls for a volume not loaded while the brick store does not answer, more of
    them than the node has server threads (3 x --max-sessions + 32 = 44): first each with a 1 s
    deadline, then each cancelled by its client. The open's brick store calls carry the
    caller's deadline and cancellation, so each call's server thread is free once its caller
    has given up: a short call and a RenderImage on a loaded volume are answered right after,
    instead of RESOURCE_EXHAUSTED for the 30 s that each open waited on GetVolume."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--max-sessions", "4")
    rc = render.connect(rn.addr, timeout=60)
    first = rc.render_image("ct_c", size=(32, 32))[0]  # loaded, its bricks resident
    sigstop(bs)
    try:
        opens = [rc.stub.OpenSession.future(pb.OpenSessionRequest(volume_id="ct_a"), timeout=1)
                 for _ in range(60)]
        assert wait_until(lambda: all(f.done() for f in opens), 20), "opens still running"
        codes = {f.code() for f in opens}
        assert codes <= {grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.RESOURCE_EXHAUSTED}, codes
        assert wait_until(lambda: short_call_answers(rc), 10), \
            "no server thread free 10 s after the opens' deadlines"

        opens = [rc.stub.OpenSession.future(pb.OpenSessionRequest(volume_id="ct_a"), timeout=60)
                 for _ in range(60)]
        time.sleep(1)  # the opens reach the node (those beyond its threads are refused)
        assert sum(not f.done() for f in opens) >= 30, "the opens did not wait on the store"
        for f in opens:
            f.cancel()
        assert wait_until(lambda: short_call_answers(rc), 10), \
            "no server thread free 10 s after the opens were cancelled"
        # The loaded volume renders from its cache (the check of its store gives up after 2 s).
        np.testing.assert_array_equal(rc.render_image("ct_c", size=(32, 32), timeout=5)[0], first)
    finally:
        os.kill(bs.proc.pid, signal.SIGCONT)
    with rc.open_session("ct_a") as s:  # the store answers again: the volume opens
        assert list(s.info.volume.dims) == [64, 64, 64]
    rc.close()


def test_non_finite_slice_normal_is_refused(value_node):
    """A NaN or infinite slice.normal is INVALID_ARGUMENT, as every other non-finite number of a
    view (it used to fall back to the camera plane silently); an unset one still means the plane
    through the camera's centre."""
    rn, rc = value_node
    for n in (pb.Vec3(x=float("nan"), y=0, z=1), pb.Vec3(x=float("inf"), y=0, z=0)):
        v = pb.ViewUpdate(width=32, height=32, mode=pb.RENDER_MODE_SLICE,
                          slice=pb.Slice(normal=n, up=pb.Vec3(z=1)))
        with pytest.raises(grpc.RpcError) as e:
            rc.render_image_frame("val_u16", v)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "slice.normal" in e.value.details()
    f = rc.render_image_frame("val_u16", pb.ViewUpdate(width=32, height=32, mode=pb.RENDER_MODE_SLICE))
    assert f.converged


def test_a_slice_plane_moves_only_a_slice_view(value_node):
    """A viewer that goes from an MPR back to MIP or DVR may keep the view's ``slice`` (the proto
    uses it in SLICE mode only): the view is drawn from its own camera, exactly as without the
    slice. The slice's normal used to place the camera of every mode, so the MIP came from the
    side of the plane instead of the front."""
    rn, rc = value_node
    plane = pb.Slice(origin=pb.Vec3(x=0, y=0, z=10), normal=pb.Vec3(x=1), up=pb.Vec3(z=1))
    for mode, kw in (("mip", dict(pixel_format="float32")), ("dvr", {})):
        u = aligned_view(mode)
        plain = rc.render_image_frame("val_u16", u, **kw)
        u.slice.CopyFrom(plane)
        with_plane = rc.render_image_frame("val_u16", u, **kw)
        a, b = (f.value if f.value is not None else f.rgba for f in (plain, with_plane))
        np.testing.assert_array_equal(b, a, err_msg=mode)
    # In SLICE mode the plane still places the view: seen along +x, not from the front.
    u = aligned_view("slice")
    front, _ = rc.render_image("val_u16", u, pixel_format="float32")
    u.slice.CopyFrom(plane)
    side, _ = rc.render_image("val_u16", u, pixel_format="float32")
    assert not np.array_equal(np.isnan(front), np.isnan(side))


def test_transfer_points_in_stored_units_with_a_negative_rescale_slope(procs, tmp_path):
    """On a store whose rescale slope is negative, transfer-function points sorted in stored units
    (the protocol's default units) are accepted, and render as the same points given in modality
    units, which run the other way."""
    import json

    root = tmp_path / "root"
    root.mkdir()
    raw = tmp_path / "neg.raw"
    value_volume("uint16", 7).astype("<u2").tofile(raw)
    (tmp_path / "neg.json").write_text(json.dumps({
        "dims": list(VALUE_DIMS), "dtype": "uint16", "spacing": [1, 1, 1],
        "rescale": {"slope": -1, "intercept": 1000}}))
    run([tool("gvx-prefilter"), raw, "-o", root / "neg.gvx", "--brick", 16, "--quiet"])
    brickstore, node = procs
    bs = brickstore(root)
    rn = node(bs.addr)
    rc = render.connect(rn.addr, timeout=30)
    stored = [(100, 0.0), (900, 0.5), (1500, 1.0)]  # ascending in stored units
    images = []
    for units, pts in ((False, stored), (True, sorted((1000 - s, a) for s, a in stored))):
        v = pb.ViewUpdate(width=48, height=48, modality_units=units, transfer_function=pb.TransferFunction(
            points=[pb.TransferPoint(value=s, r=1, g=0.8, b=0.6, a=a) for s, a in pts]))
        f = rc.render_image_frame("neg", v)
        assert f.converged
        images.append(rgb(f.rgba))
    assert images[0].max() > 0
    np.testing.assert_array_equal(images[0], images[1])
    rc.close()


def test_frame_numbers_increase_over_the_streams_of_a_session(stores, procs):
    """Frame.frame_number is per session (render.proto): a second Interact stream on the same
    session goes on from the first's last number instead of starting again at 1."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr)
    rc = render.connect(rn.addr, timeout=30)
    s = rc.open_session("ct_a")
    numbers = []
    for view in ("anterior", "left"):
        stream = render.Session(rc, s.info)  # a new stream on the same session
        stream.set_view(size=(48, 48), view=view)
        stream.end_stream()
        numbers += [f.number for f in stream.frames(timeout=30)]
    assert numbers == list(range(1, len(numbers) + 1)), numbers
    s.close()
    rc.close()


def test_a_newer_view_abandons_the_full_size_frame_in_progress(node, stores, tmp_path):
    """A CPU node stops a full-size frame part-way when its session sends a newer view, so the
    newer view does not wait behind it (FrameStats.abandoned_frames counts such frames). The
    abandoned frame is never sent, and the newer view converges on the image gvx-snap renders.
    View 2 is QUALITY_FULL at the node's largest frame (8.3 Mpixel: 0.1 s on 16 cores, 0.7 s on
    2), so its first frame is still rendering when view 3 comes 20 ms later."""
    bs, rn, rc = node
    big = (3840, 2160)
    with rc.open_session("ct_a") as s:
        s.set_view(size=(64, 64), view="left", delivery="full")
        stream_until_converged(s, timeout=60)  # the bricks are resident: view 2 renders at once
        s.set_view(size=big, view="anterior", delivery="full")
        time.sleep(0.02)
        seq = s.set_view(size=SIZE, view="right", delivery="full")
        frames = stream_until_converged(s, timeout=60)
    last = frames[-1]
    assert [f.sequence for f in frames] == [seq], "view 2 (superseded, never converged) was sent"
    assert last.stats.abandoned_frames >= 1
    assert last.rgba.shape == (SIZE[1], SIZE[0], 4)
    core = snap(stores, "ct_a", tmp_path / "core.png", "--size", "128x128", "--device", "cpu",
                "--view", "right")
    assert rms(rgb(last.rgba), core) <= 1.0


def replace_store(root, vid, new):
    """Writes `new` over root/vid.gvx the way gvx-prefilter does: a dotfile, then a rename."""
    tmp = root / f".{vid}.gvx.tmp-{os.getpid()}"
    shutil.copy(new, tmp)
    os.replace(tmp, root / f"{vid}.gvx")


def stream_end(session, timeout=30):
    """Reads the session's stream to its end, for at most `timeout` s: the grpc status it ended
    with (OK: none; None: still going)."""
    deadline = time.monotonic() + timeout
    try:
        for _ in session.frames(timeout=timeout):
            if time.monotonic() > deadline:
                return None, "still streaming"
    except grpc.RpcError as e:
        return e.code(), e.details()
    return grpc.StatusCode.OK, ""


def scan_stack(stores, procs, tmp_path, *node_args):
    """ct_a served as volume "scan" from a folder of its own (so a test can replace or remove
    it), a brick store and a node on it, and a client: (root, node, client)."""
    root = tmp_path / "root"
    root.mkdir()
    shutil.copy(stores / "ct_a.gvx", root / "scan.gvx")
    brickstore, node = procs
    bs = brickstore(root)
    rn = node(bs.addr, *node_args)
    return root, rn, render.connect(rn.addr, timeout=30)


def coarse_session(rc):
    """A session on "scan" converged on a small view: coarse levels only, its stream open."""
    s = rc.open_session("scan")
    s.set_view(size=(32, 32), view="anterior")
    stream_until_converged(s)
    return s


def wait_for_log(proc, text, timeout=10):
    """Waits (at most `timeout` s) until the process's log holds `text`; its log then."""
    deadline = time.monotonic() + timeout
    while text not in proc.stderr() and time.monotonic() < deadline:
        time.sleep(0.1)
    return proc.stderr()


def test_a_store_replaced_under_the_same_id(stores, procs, tmp_path):
    """A scan re-processed and written again under the same id. A session opened on the old
    store ends with FAILED_PRECONDITION, whether the node learns of the new store from a fetch
    (the brick store refuses the old header CRC) or from a new session's open, instead of
    mixing bricks of two scans or never converging. A new session renders the new store."""
    root, rn, rc = scan_stack(stores, procs, tmp_path)

    # 1. Found by a fetch: the old session asks for bricks it has not got.
    old = coarse_session(rc)
    replace_store(root, "scan", stores / "ct_c.gvx")  # same dims, other voxels
    old.set_view(size=(256, 256), view="anterior", quality=4.0)  # asks for level-0 bricks
    code, why = stream_end(old)
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "replaced" in why, (code, why)
    with rc.open_session("scan") as s:
        s.set_view(size=SIZE, view="left")
        last = stream_until_converged(s)[-1]
    core = snap(root, "scan", tmp_path / "c.png", "--size", "128x128", "--device", "cpu",
                "--view", "left")
    assert rms(rgb(last.rgba), core) <= 1.0
    old.close()

    # 2. Found when a session opens: every brick the old session needs is resident.
    old = coarse_session(rc)
    replace_store(root, "scan", stores / "ct_b.gvx")  # other dims
    with rc.open_session("scan") as s:
        assert list(s.info.volume.dims) == [64, 48, 40]
        s.set_view(size=SIZE, view="left")
        last = stream_until_converged(s)[-1]
    core = snap(root, "scan", tmp_path / "b.png", "--size", "128x128", "--device", "cpu",
                "--view", "left")
    assert rms(rgb(last.rgba), core) <= 1.0
    code, why = stream_end(old)
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "replaced" in why, (code, why)
    old.close()
    rc.close()
    assert "was replaced on the brick store" in rn.stderr()


def test_a_replaced_volume_found_by_a_fetch_is_freed(stores, procs, tmp_path):
    """protocol.md: the sessions of a replaced volume are freed, and the old store's cache too,
    also when a fetch (not a new session's open) found the new store: no session has to open on
    the id again for the old volume to go."""
    root, rn, rc = scan_stack(stores, procs, tmp_path)
    old = coarse_session(rc)
    replace_store(root, "scan", stores / "ct_c.gvx")
    old.set_view(size=(256, 256), view="anterior", quality=4.0)  # asks for level-0 bricks
    code, why = stream_end(old)
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "replaced" in why, (code, why)
    wait_for_log(rn, "volume scan freed")
    log = rn.stderr()
    assert "session on scan closed (volume replaced)" in log
    assert "volume scan freed (replaced on the brick store), 0 loaded" in log, log
    # Freed: a later stream on its id names an unknown session.
    ghost = render.Session(rc, pb.OpenSessionResponse(session_id=old.session_id))
    ghost.set_view(size=(32, 32))
    assert stream_end(ghost)[0] == grpc.StatusCode.NOT_FOUND
    rc.close()


def test_a_store_removed_during_a_session_ends_it(stores, procs, tmp_path):
    """A store deleted from the brick store's folder while a session views it: the session's
    next fetch is refused NOT_FOUND, and the session ends with NOT_FOUND ("removed") and is
    freed, instead of asking for the same bricks for ever and never converging."""
    root, rn, rc = scan_stack(stores, procs, tmp_path)
    s = coarse_session(rc)
    (root / "scan.gvx").unlink()
    s.set_view(size=(256, 256), view="anterior", quality=4.0)  # asks for level-0 bricks
    code, why = stream_end(s)
    assert code == grpc.StatusCode.NOT_FOUND and "removed" in why, (code, why)
    wait_for_log(rn, "volume scan freed")
    assert "volume scan was removed from the brick store" in rn.stderr()
    assert "volume scan freed" in rn.stderr()
    with pytest.raises(grpc.RpcError) as e:
        rc.open_session("scan")
    assert e.value.code() == grpc.StatusCode.NOT_FOUND
    rc.close()


def test_a_replaced_volume_is_freed_before_the_new_store_loads(stores, procs, tmp_path):
    """--cache-gb bounds the node's brick caches also while a store is replaced under a session
    still streaming: the old store's cache (of no use once that session has ended) is freed
    before the new store's is allocated, so the node never holds both (with --max-volumes 1,
    twice its budget). The log's order shows it."""
    root, rn, rc = scan_stack(stores, procs, tmp_path, "--max-volumes", "1")
    old = coarse_session(rc)  # its stream stays open: the session holds the volume
    replace_store(root, "scan", stores / "ct_b.gvx")
    with rc.open_session("scan") as s:
        log = rn.stderr()
        assert list(s.info.volume.dims) == [64, 48, 40]
        s.set_view(size=(32, 32), view="left")
        stream_until_converged(s)
    assert log.count("volume scan loaded") == 2, log
    freed = log.find("volume scan freed (replaced on the brick store)")
    assert 0 <= freed < log.rfind("volume scan loaded"), log
    code, why = stream_end(old)
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "replaced" in why, (code, why)
    old.close()
    rc.close()


class BrickStoreProxy:
    """A brick store in front of a real one: every call forwarded to `upstream` ("host:port")
    as bytes, unchanged, with its deadline, and the server-streaming ones (as brickstore.proto's
    descriptor says) streamed back as they come. `before(method)` runs on the call's thread just
    before it is forwarded (a test changes the store's folder there); `calls` gets (method, grpc
    status code) as each call ends. No TLS or token. `stop()` ends it."""

    def __init__(self, upstream, before=lambda method: None):
        from concurrent import futures

        from gvx_client._proto import brickstore_pb2

        service = brickstore_pb2.DESCRIPTOR.services_by_name["BrickStore"]
        opts = [("grpc.max_receive_message_length", 64 << 20),
                ("grpc.max_send_message_length", 64 << 20)]
        self.calls = []
        self._before = before
        self._channel = grpc.insecure_channel(upstream, options=opts)
        handlers = {}
        for m in service.methods:
            assert not m.client_streaming, m.name
            path = f"/{service.full_name}/{m.name}"
            if m.server_streaming:
                handlers[m.name] = grpc.unary_stream_rpc_method_handler(
                    self._stream(m.name, self._channel.unary_stream(path)))
            else:
                handlers[m.name] = grpc.unary_unary_rpc_method_handler(
                    self._unary(m.name, self._channel.unary_unary(path)))
        self._server = grpc.server(futures.ThreadPoolExecutor(8), options=opts)
        self._server.add_generic_rpc_handlers(
            [grpc.method_handlers_generic_handler(service.full_name, handlers)])
        self.addr = f"127.0.0.1:{self._server.add_insecure_port('127.0.0.1:0')}"
        self._server.start()

    def _unary(self, name, upstream):
        def handle(request, context):
            self._before(name)
            try:
                reply = upstream(request, timeout=context.time_remaining())
            except grpc.RpcError as e:
                self.calls.append((name, e.code()))
                context.abort(e.code(), e.details())
            self.calls.append((name, grpc.StatusCode.OK))
            return reply
        return handle

    def _stream(self, name, upstream):
        def handle(request, context):
            self._before(name)
            call = upstream(request, timeout=context.time_remaining())
            context.add_callback(call.cancel)  # the node went away: so does the upstream call
            try:
                yield from call
            except grpc.RpcError as e:
                self.calls.append((name, e.code()))
                context.abort(e.code(), e.details())
            self.calls.append((name, grpc.StatusCode.OK))
        return handle

    def stop(self):
        self._server.stop(None)
        self._channel.close()


class _RefusingProxy(BrickStoreProxy):
    """A BrickStoreProxy that refuses every FetchBricks with INVALID_ARGUMENT (not the limit:
    the store's --max-keys stays as GetVolume says)."""

    def _stream(self, name, upstream):
        if name != "FetchBricks":
            return super()._stream(name, upstream)

        def handle(request, context):
            self.calls.append((name, grpc.StatusCode.INVALID_ARGUMENT))
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "refused by the test")
            yield
        return handle


def test_a_fetch_refused_for_another_reason_is_not_asked_about_in_a_loop(stores, procs):
    """A FetchBricks refused with INVALID_ARGUMENT when the store's limit has not gone down: the
    node reads the limit again at most once a second (not once per refused request, as often as
    the renderer retries its bricks), asks nothing more of the store, and logs the refusal."""
    brickstore, node = procs
    bs = brickstore(stores)
    proxy = _RefusingProxy(bs.addr)
    try:
        rn = node(proxy.addr)
        rc = render.connect(rn.addr, timeout=30)
        s = rc.open_session("ct_a")
        s.set_view(size=(64, 64), view="anterior")
        t0 = time.monotonic()
        for f in s.frames(timeout=10):
            assert not f.converged
            if time.monotonic() - t0 > 3:
                break
        elapsed = time.monotonic() - t0
        refused = sum(c[0] == "FetchBricks" for c in proxy.calls)
        rereads = sum(c[0] == "GetVolume" for c in proxy.calls) - 1  # the open's
        assert refused >= 2, proxy.calls
        assert 1 <= rereads <= elapsed + 2, (rereads, refused, elapsed)
        log = wait_for_log(rn, "FetchBricks refused (INVALID_ARGUMENT)")
        assert "refused by the test" in log, log
        assert "now takes at most" not in log, log
        s.close()
        rc.close()
    finally:
        proxy.stop()


class _IndexCountingProxy(BrickStoreProxy):
    """A BrickStoreProxy that counts in `index_reads` the GetVolume calls that ask for the index
    (omit_index false: a volume's open, not the check of a loaded one)."""

    def __init__(self, upstream, before=lambda method: None):
        self.index_reads = []
        super().__init__(upstream, before)

    def _unary(self, name, upstream):
        handle = super()._unary(name, upstream)
        if name != "GetVolume":
            return handle
        from gvx_client._proto import brickstore_pb2

        def counted(request, context):
            if not brickstore_pb2.GetVolumeRequest.FromString(request).omit_index:
                self.index_reads.append(1)
            return handle(request, context)
        return counted


def holding(method, armed=None):
    """A brick store proxy's `before` hook that holds every call of `method` (only while the
    event `armed` is set, when given) until `release` is set; `arrived` is set by the first one
    held. Returns (hook, arrived, release)."""
    arrived, release = threading.Event(), threading.Event()

    def before(m):
        if m == method and (armed is None or armed.is_set()):
            arrived.set()
            release.wait(60)

    return before, arrived, release


def test_concurrent_opens_of_a_volume_read_its_index_once(stores, procs):
    """OpenSession calls for one volume not yet loaded, at once, while the brick store is slow
    to answer: one open at a time per volume id, the others wait for it and share the volume it
    loaded, so the index is read once for 8 sessions, not once per call. When the open under way
    fails (its client's 1.5 s deadline passes first), the next waiting call opens in its turn."""
    brickstore, node = procs
    bs = brickstore(stores)
    before, arrived, release = holding("GetVolume")
    proxy = _IndexCountingProxy(bs.addr, before)
    try:
        rn = node(proxy.addr, "--max-sessions", "16")
        rc = render.connect(rn.addr, timeout=30)
        req = pb.OpenSessionRequest(volume_id="ct_a")
        short = rc.stub.OpenSession.future(req, timeout=1.5)
        assert arrived.wait(10), "the open did not reach the brick store"
        opens = [rc.stub.OpenSession.future(req, timeout=30) for _ in range(7)]
        assert wait_until(lambda: short.done(), 10)
        assert short.code() == grpc.StatusCode.DEADLINE_EXCEEDED, short.code()
        assert wait_until(lambda: len(proxy.index_reads) >= 2, 10), "no other call opened"
        time.sleep(0.5)  # any further open would reach the store now
        release.set()
        ids = {f.result().session_id for f in opens}
        assert len(ids) == 7, ids
        assert len(proxy.index_reads) == 2, proxy.index_reads
        assert rn.stderr().count("volume ct_a loaded") == 1, rn.stderr()
        for i in ids:
            rc.stub.CloseSession(pb.CloseSessionRequest(session_id=i), timeout=10)
        rc.close()
    finally:
        release.set()
        proxy.stop()


def test_freeing_a_volume_whose_fetch_waits_holds_up_no_other_call(stores, procs):
    """A volume without sessions whose FetchBricks waits on a brick store that does not answer
    it is freed for another volume (--max-volumes 2): the free cancels that call and stops the
    volume's threads without holding the node's volume lock, so the open that needed the slot
    answers within its 7 s deadline (the stalled call would have held it for its 10 s), and a
    RenderImage on the other loaded volume within its 5 s meanwhile. The cancelled call does not
    mark the brick store unreachable."""
    brickstore, node = procs
    bs = brickstore(stores)
    stall = threading.Event()
    before, stalled, release = holding("FetchBricks", stall)
    proxy = BrickStoreProxy(bs.addr, before)
    try:
        rn = node(proxy.addr, "--max-volumes", "2")
        rc = render.connect(rn.addr, timeout=60)
        keep = rc.open_session("ct_c")  # holds ct_c, its view's bricks resident
        keep.set_view(size=(32, 32))
        stream_until_converged(keep)
        first = rc.render_image("ct_c", size=(32, 32))[0]
        stall.set()
        s = rc.open_session("ct_a")  # 2 of 2 loaded
        s.set_view(size=(64, 64))
        assert stalled.wait(20), "ct_a asked for no bricks"
        s.close()  # ct_a: no sessions, its fetch waiting on the store
        done = {}

        def open_b():
            try:
                rc.stub.OpenSession(pb.OpenSessionRequest(volume_id="ct_b"), timeout=7)
                done["ct_b"] = "OK"
            except grpc.RpcError as e:
                done["ct_b"] = e.code().name

        t = threading.Thread(target=open_b)
        t.start()
        time.sleep(0.5)  # the open frees ct_a
        again = rc.render_image("ct_c", size=(32, 32), timeout=5)[0]
        t.join(30)
        assert done == {"ct_b": "OK"}, done
        np.testing.assert_array_equal(first, again)
        log = rn.stderr()
        assert "volume ct_a freed (its cache share was needed for another volume)" in log, log
        assert "unreachable" not in log, log
        keep.close()
        rc.close()
    finally:
        release.set()
        proxy.stop()


def test_a_store_replaced_between_the_two_calls_of_an_open(procs, tmp_path):
    """A store replaced under its id after the node's GetVolume and before its GetBrickIndex
    (an index too large to come inline): the brick store refuses the index of the header the
    node expects (FAILED_PRECONDITION) and the node opens the volume again, so the session
    opens on the new store and renders it, instead of failing INTERNAL. A proxy between the
    node and a real brick store replaces the file at the first GetBrickIndex it forwards."""
    import json

    src = tmp_path / "src"
    src.mkdir()

    def store(name, dims, solid):
        """A CT store of 4-voxel bricks: air but for `solid(x, y, z)` (a mask), so its bricks are
        mostly constant (no payload) and the file small, its index (the max and min pyramids'
        too) large: 3.6 MB at 128^3, more than the 2 MiB a brick store with --max-message-mb 4
        sends inline."""
        zz, yy, xx = np.meshgrid(*(np.arange(n) for n in dims[::-1]), indexing="ij")
        np.where(solid(xx, yy, zz), 2000, 0).astype("<u2").tofile(src / f"{name}.raw")
        (src / f"{name}.json").write_text(json.dumps({
            "dims": list(dims), "dtype": "uint16", "spacing": [2, 2, 2],
            "origin": [-128, -128, -120], "modality": "CT",
            "rescale": {"slope": 1, "intercept": -1024}}))
        run([tool("gvx-prefilter"), src / f"{name}.raw", "-o", src / f"{name}.gvx", "--brick", 4,
             "--codec", "lz4", "--quiet"])
        return src / f"{name}.gvx"

    # Other dims, another shape.
    old = store("old", (128, 128, 128),
                lambda x, y, z: (x - 50) ** 2 + (y - 64) ** 2 + (z - 64) ** 2 < 30 ** 2)
    new = store("new", (128, 128, 120),
                lambda x, y, z: (abs(x - 80) < 25) & (abs(y - 60) < 30) & (abs(z - 60) < 20))
    root = tmp_path / "root"
    root.mkdir()
    shutil.copy(old, root / "scan.gvx")
    brickstore, node = procs
    bs = brickstore(root, 0, "--max-message-mb", "4")
    replaced = []

    def before(method):
        if method == "GetBrickIndex" and not replaced:
            replace_store(root, "scan", new)
            replaced.append(method)

    proxy = BrickStoreProxy(bs.addr, before)
    try:
        rn = node(proxy.addr)
        with render.connect(rn.addr, timeout=30) as rc, rc.open_session("scan") as s:
            dims = list(s.info.volume.dims)
            s.set_view(size=(64, 64), view="left")
            last = stream_until_converged(s)[-1]
    finally:
        proxy.stop()
    ok, refused = grpc.StatusCode.OK, grpc.StatusCode.FAILED_PRECONDITION
    opens = [c for c in proxy.calls if c[0] in ("GetVolume", "GetBrickIndex")][:4]
    assert opens == [("GetVolume", ok), ("GetBrickIndex", refused),
                     ("GetVolume", ok), ("GetBrickIndex", ok)], proxy.calls
    assert dims == [128, 128, 120]
    want = snap(src, "new", tmp_path / "new.png", "--size", "64x64", "--view", "left",
                "--device", "cpu")
    assert rms(rgb(last.rgba), want) <= 1.0
    other = snap(src, "old", tmp_path / "old.png", "--size", "64x64", "--view", "left",
                 "--device", "cpu")
    assert rms(other, want) > 10  # the old store's picture is another


def test_max_pixels_is_bounded_by_the_message_limit(procs):
    """--max-pixels cannot exceed what one 256 MiB frame message holds (RAW RGBA_FLOAT32 with
    depth, 20 bytes a pixel): above it the node refuses to start instead of rendering an image it
    cannot send."""
    brickstore, node = procs
    bad = node("127.0.0.1:1", "--max-pixels", str(8192 * 8192), expect_start=False)
    assert bad.wait(timeout=10) == 2 and "--max-pixels" in bad.stderr() and "13369344" in bad.stderr()


# --- Interact streams that never name a session ----------------------------------------------

def silent_streams(addr, n, release, channels=4):
    """n Interact calls that send nothing until `release` is set (then half-close), over a few
    channels, each with a 60 s deadline; returns (calls, channels)."""
    def requests():
        release.wait(120)
        return
        yield

    chans = [grpc.insecure_channel(addr) for _ in range(channels)]
    calls = [render.pb_grpc.RenderStub(chans[i % channels]).Interact(requests(), timeout=60)
             for i in range(n)]
    return calls, chans


def wait_until(cond, timeout=30):
    """Polls cond() for at most `timeout` s; its last value."""
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.05)
    return cond()


def test_idle_streams_beyond_the_cap_are_refused_and_other_calls_go_on(stores, procs):
    """Interact streams that never send a ViewUpdate, more of them than the node has server
    threads (3 x --max-sessions + 32 = 38): at most 2 x --max-sessions run, the rest are refused
    at once with RESOURCE_EXHAUSTED, and ListVolumes, OpenSession, RenderImage and Health still
    answer. Once the idle streams go, a session's stream is admitted again."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--max-sessions", "2", "--first-view-timeout-ms", "600000")
    release = threading.Event()
    calls, chans = silent_streams(rn.addr, 60, release)
    rc = render.connect(rn.addr, timeout=20)
    try:
        assert wait_until(lambda: sum(c.done() for c in calls) >= 56)
        refused = [c for c in calls if c.done()]
        assert len(refused) == 56
        assert all(c.code() == grpc.StatusCode.RESOURCE_EXHAUSTED for c in refused)
        assert "maximum of 4 Interact streams" in refused[0].details()
        assert rc.health("gvx.render.v1.Render") == "SERVING"
        assert [v.volume_id for v in rc.list_volumes()] == ["ct_a", "ct_b", "ct_c"]
        s = rc.open_session("ct_a")
        rgba, _ = rc.render_image("ct_b", size=(32, 32))
        assert rgba.shape == (32, 32, 4)
        # The 4 admitted streams still hold their slots: a session's stream is refused.
        s.set_view(size=(32, 32))
        code, why = stream_end(s)
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED, (code, why)
    finally:
        for c in calls:
            c.cancel()
        release.set()
    # Cancelled: the slots come back (the node sees the cancels a moment later).
    def streams_again():
        t = render.Session(rc, s.info)
        t.set_view(size=(32, 32))
        t.end_stream()
        code, why = stream_end(t)
        return code == grpc.StatusCode.OK

    assert wait_until(streams_again)
    assert "Interact stream(s) refused" in rn.stderr()
    s.close()
    rc.close()
    for ch in chans:
        ch.close()


def test_a_stream_without_a_first_view_is_ended(stores, procs):
    """An Interact stream whose first ViewUpdate does not come within --first-view-timeout-ms
    is ended: a last frame carries DEADLINE_EXCEEDED; a client that then closes its side gets
    that status, one that does not is cancelled. Its slot is free again afterwards, so idle
    streams cannot keep a session's stream out for longer than the timeout."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--max-sessions", "1", "--first-view-timeout-ms", "300")
    # Two streams, the node's maximum (2 x --max-sessions): one closes its side on the error
    # frame, the other never does.
    closes, never = threading.Event(), threading.Event()
    (polite,), chans_a = silent_streams(rn.addr, 1, closes, channels=1)
    (rude,), chans_b = silent_streams(rn.addr, 1, never, channels=1)
    try:
        for call in (polite, rude):
            last = next(call)
            assert last.error_code == grpc.StatusCode.DEADLINE_EXCEEDED.value[0]
            assert "no ViewUpdate came within 300 ms" in last.error_message
            assert not last.image
        closes.set()
        with pytest.raises(grpc.RpcError) as e:
            next(polite)
        assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert "no ViewUpdate came within" in e.value.details()  # the node's, not the deadline
        with pytest.raises(grpc.RpcError) as e:
            next(rude)
        assert e.value.code() == grpc.StatusCode.CANCELLED
        # Both slots are free: a session streams to convergence.
        rc = render.connect(rn.addr, timeout=20)
        with rc.open_session("ct_a") as s:
            s.set_view(size=(48, 48))
            stream_until_converged(s)
        rc.close()
    finally:
        never.set()
        for ch in chans_a + chans_b:
            ch.close()


def small_window_channel(addr):
    """A channel whose streams' flow-control windows stay at HTTP/2's initial 64 KiB: no BDP
    probing, which would let the client's transport take in more of the frames than it reads
    (and so a node's writes block sooner, at a size that does not depend on earlier traffic)."""
    return grpc.insecure_channel(addr, options=[("grpc.http2.bdp_probe", 0),
                                                ("grpc.max_receive_message_length", 256 << 20)])


def unread_stream(channel, session, view, release):
    """An Interact call on `session` that sends `view` and then nothing until `release` is set,
    and whose frames nobody reads."""
    u = pb.ViewUpdate()
    u.CopyFrom(view)
    u.session_id, u.sequence = session.session_id, 1

    def requests():
        yield u
        release.wait(120)

    return render.pb_grpc.RenderStub(channel).Interact(requests())


def open_when_free(rc, vid, timeout=20):
    """A session on `vid` as soon as the node has a free slot (None after `timeout` s)."""
    got = []

    def try_open():
        try:
            got.append(rc.open_session(vid))
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, e
        return bool(got)

    return got[0] if wait_until(try_open, timeout) else None


def test_a_client_that_reads_no_frames_is_ended(stores, procs):
    """A client that sends a view and then never reads: once a frame fills the stream's
    flow-control window the node's write blocks, and --write-stall-timeout-ms later the node
    ends the stream with DEADLINE_EXCEEDED naming the option and frees the session, so a new
    one opens under --max-sessions 1. Not ended: a client that reads such frames through the
    same small window (each write waits for it, but not for long), and one that reads nothing
    but has had only small frames (they fit the window: a quiet stream is not a stalled one)."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--max-sessions", "1", "--write-stall-timeout-ms", "2000")
    ch = small_window_channel(rn.addr)
    rc = render.RenderClient(ch, timeout=20)
    # 1024 x 1024 RAW RGBA with depth: 8 MiB, one converged frame; 128 windows of 64 KiB.
    big = render.make_view(size=(1024, 1024), encoding="raw", depth=True, delivery="full")
    release = threading.Event()
    calls = []
    try:
        with rc.open_session("ct_a") as s:
            for view in ("anterior", "left"):  # the second with the bricks resident
                big.named_view = view
                s.set_view(big)
                assert stream_until_converged(s, timeout=60)[-1].rgba.shape == (1024, 1024, 4)
        # Small frames, never read: nothing blocks, so nothing ends (2 x the bound).
        s = open_when_free(rc, "ct_a")
        calls.append(unread_stream(ch, s, render.make_view(size=(32, 32)), release))
        time.sleep(4)
        with pytest.raises(grpc.RpcError) as e:
            rc.open_session("ct_b")
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "frame write stalled" not in rn.stderr()
        calls[-1].cancel()
        # Large frames, never read: ended, and the session freed.
        s = open_when_free(rc, "ct_a")
        assert s is not None
        t0 = time.monotonic()
        calls.append(unread_stream(ch, s, big, release))
        t = open_when_free(rc, "ct_b", timeout=60)
        assert t is not None, "the stalled stream's session was not freed"
        assert time.monotonic() - t0 >= 2.0  # not before the bound
        # The status came with the node's cancel; grpcio hands it over once the client reads
        # (the frame it had in part is dropped).
        with pytest.raises(grpc.RpcError) as e:
            for _ in calls[-1]:
                pass
        assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED, e.value
        assert "--write-stall-timeout-ms" in e.value.details(), e.value.details()
        t.set_view(size=(48, 48))
        stream_until_converged(t)
        t.close()
    finally:
        release.set()
        for c in calls:
            c.cancel()
        ch.close()
    assert rn.stderr().count("frame write stalled") == 1
    assert "could not be sent for 2000 ms" in rn.stderr()


# --- A raw HTTP/2 client: answers that the client takes into no window ------------------------

H2_DATA, H2_HEADERS, H2_RST_STREAM, H2_SETTINGS, H2_PING, H2_GOAWAY = 0, 1, 3, 4, 6, 7
H2_WINDOW_UPDATE, H2_CONTINUATION = 8, 9
H2_END_STREAM = H2_ACK = 0x1
H2_END_HEADERS, H2_PADDED, H2_PRIORITY = 0x4, 0x8, 0x20


def h2_frame(kind, flags, stream, payload=b""):
    return (len(payload).to_bytes(3, "big") + bytes([kind, flags]) + stream.to_bytes(4, "big")
            + payload)


def hpack_int(value, prefix_bits):
    """An HPACK integer (RFC 7541 5.1), the bits above its prefix zero."""
    limit = (1 << prefix_bits) - 1
    if value < limit:
        return bytes([value])
    out = [limit]
    value -= limit
    while value >= 128:
        out.append(value % 128 + 128)
        value //= 128
    return bytes(out + [value])


def hpack_literal(name, value):
    """A header field as a literal without indexing, with a new name, no Huffman coding (RFC
    7541 6.2.2)."""
    name, value = name.encode(), value.encode()
    return b"\0" + hpack_int(len(name), 7) + name + hpack_int(len(value), 7) + value


class HpackDecoder:
    """Enough of RFC 7541 to read gRPC's answer headers: indexed and literal fields, the dynamic
    table and its size updates. Static-table names other than those below, and Huffman-coded
    strings, come out as placeholders (gRPC writes grpc-status and grpc-message uncoded)."""

    STATIC = {8: (":status", "200"), 31: ("content-type", "")}

    def __init__(self):
        self.table = []  # the dynamic table, newest first
        self.max_size = 4096

    @staticmethod
    def _int(data, i, prefix_bits):
        limit = (1 << prefix_bits) - 1
        value, i = data[i] & limit, i + 1
        if value < limit:
            return value, i
        shift = 0
        while True:
            b, i = data[i], i + 1
            value += (b & 127) << shift
            shift += 7
            if not b & 128:
                return value, i

    def _string(self, data, i):
        huffman = data[i] & 0x80
        n, i = self._int(data, i, 7)
        return ("<huffman>" if huffman else data[i:i + n].decode("latin-1")), i + n

    def _entry(self, index):
        if index > 61:
            return self.table[index - 62]
        return self.STATIC.get(index, (f"static:{index}", ""))

    def _evict(self):
        while sum(32 + len(n) + len(v) for n, v in self.table) > self.max_size:
            self.table.pop()

    def decode(self, block):
        fields, i = [], 0
        while i < len(block):
            b = block[i]
            if b & 0x80:  # indexed field
                index, i = self._int(block, i, 7)
                fields.append(self._entry(index))
            elif b & 0x40 or not b & 0x20:  # literal: with incremental indexing, without, never
                indexed = bool(b & 0x40)
                index, i = self._int(block, i, 6 if indexed else 4)
                if index:
                    name = self._entry(index)[0]
                else:
                    name, i = self._string(block, i)
                value, i = self._string(block, i)
                fields.append((name, value))
                if indexed:
                    self.table.insert(0, (name, value))
                    self._evict()
            else:  # dynamic table size update
                self.max_size, i = self._int(block, i, 5)
                self._evict()
        return fields


class RawUnaryCall:
    """One unary call of the render service (`method`, stream 1) on a connection of its own,
    written as raw HTTP/2 so that the test, not a gRPC library, decides what the client does: it
    offers the answer a stream window of `window` bytes and, unless `read`, never opens it
    further (no WINDOW_UPDATE), while its reader thread answers every PING (so the node's
    keepalive finds it alive) and SETTINGS. `timeout` (e.g. "3S"): the call's grpc-timeout.
    `method` may also name another service's ("grpc.health.v1.Health/Check"). `request` None:
    nothing is sent after the headers and the client's side stays open (a streaming call whose
    client has sent no message yet).
    What comes on stream 1 is kept: the header blocks (as dicts, with the time they came), the
    DATA bytes, a RST_STREAM; and whether the connection went away (GOAWAY, EOF)."""

    def __init__(self, addr, request, window, read, method="RenderImage", timeout=None):
        host, port = addr.rsplit(":", 1)
        self.read = read
        self.cond = threading.Condition()
        self.headers = []       # (monotonic time, {name: value}, END_STREAM)
        self.data = b""         # stream 1's DATA payloads (the gRPC-framed answer)
        self.reset = None       # RST_STREAM's error code
        self.gone = None        # why the connection ended: "GOAWAY ...", "EOF", an OSError
        self.pings = 0          # PINGs answered
        self._block, self._end_stream = b"", False  # a header block until END_HEADERS
        self._hpack = HpackDecoder()
        self._stop = threading.Event()
        self.sock = socket.create_connection((host, int(port)), timeout=10)
        self.sock.settimeout(0.2)
        if "/" in method:
            path = f"/{method}"
        else:
            rpc = pb.DESCRIPTOR.services_by_name["Render"].methods_by_name[method]
            path = f"/{rpc.containing_service.full_name}/{rpc.name}"
        fields = [(":method", "POST"), (":scheme", "http"), (":path", path), (":authority", addr),
                  ("content-type", "application/grpc"), ("te", "trailers")]
        if timeout:
            fields.append(("grpc-timeout", timeout))
        block = b"".join(hpack_literal(n, v) for n, v in fields)
        settings = (2).to_bytes(2, "big") + (0).to_bytes(4, "big")  # ENABLE_PUSH 0
        settings += (4).to_bytes(2, "big") + window.to_bytes(4, "big")  # INITIAL_WINDOW_SIZE
        out = (b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + h2_frame(H2_SETTINGS, 0, 0, settings)
               + h2_frame(H2_HEADERS, H2_END_HEADERS, 1, block))
        if request is not None:
            body = request.SerializeToString()
            out += h2_frame(H2_DATA, H2_END_STREAM, 1, b"\0" + len(body).to_bytes(4, "big") + body)
        if read:  # room for the whole answer at once, on the stream and the connection
            out += h2_frame(H2_WINDOW_UPDATE, 0, 1, (1 << 30).to_bytes(4, "big"))
            out += h2_frame(H2_WINDOW_UPDATE, 0, 0, (1 << 30).to_bytes(4, "big"))
        self.sock.sendall(out)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = self.sock.recv(1 << 16)
            except socket.timeout:
                continue
            except OSError as e:
                chunk, why = b"", repr(e)
            else:
                why = "EOF"
            if not chunk:
                with self.cond:
                    self.gone = self.gone or why
                    self.cond.notify_all()
                return
            buf += chunk
            while len(buf) >= 9 and len(buf) >= 9 + int.from_bytes(buf[:3], "big"):
                n = int.from_bytes(buf[:3], "big")
                kind, flags = buf[3], buf[4]
                stream = int.from_bytes(buf[5:9], "big") & 0x7FFFFFFF
                payload, buf = buf[9:9 + n], buf[9 + n:]
                with self.cond:
                    self._frame(kind, flags, stream, payload)
                    self.cond.notify_all()

    def _frame(self, kind, flags, stream, payload):
        if kind == H2_SETTINGS and not flags & H2_ACK:
            self.sock.sendall(h2_frame(H2_SETTINGS, H2_ACK, 0))
        elif kind == H2_PING and not flags & H2_ACK:
            self.sock.sendall(h2_frame(H2_PING, H2_ACK, 0, payload))
            self.pings += 1
        elif kind == H2_GOAWAY:
            self.gone = f"GOAWAY {int.from_bytes(payload[4:8], 'big')}"
        elif stream != 1:
            pass
        elif kind == H2_RST_STREAM:
            self.reset = int.from_bytes(payload[:4], "big")
        elif kind in (H2_DATA, H2_HEADERS, H2_CONTINUATION):
            if kind != H2_CONTINUATION and flags & H2_PADDED:
                payload = payload[1:len(payload) - payload[0]]
            if kind == H2_DATA:
                self.data += payload
                return
            if kind == H2_HEADERS:
                if flags & H2_PRIORITY:
                    payload = payload[5:]
                self._end_stream = bool(flags & H2_END_STREAM)
            self._block += payload
            if flags & H2_END_HEADERS:
                fields = dict(self._hpack.decode(self._block))
                self.headers.append((time.monotonic(), fields, self._end_stream))
                self._block = b""

    def ended(self):
        """Whether stream 1 has ended: trailers (a header block with END_STREAM), a
        RST_STREAM, or the connection gone."""
        return (any(end for _, _, end in self.headers) or self.reset is not None
                or self.gone is not None)

    def wait(self, cond, timeout):
        """Waits at most `timeout` s for cond() (called under the lock); its last value."""
        with self.cond:
            return self.cond.wait_for(cond, timeout)

    def trailers(self):
        """(time, fields) of the header block that ended stream 1; None if none did."""
        return next(((t, h) for t, h, end in self.headers if end), None)

    def deadline_exceeded(self):
        """Asserts that stream 1 ended in trailers with grpc-status 4 (DEADLINE_EXCEEDED, as the
        servers' write-stall bound ends a call) and returns (their time, the status message)."""
        assert self.trailers() is not None, (self.headers, self.reset, self.gone)
        t, trailers = self.trailers()
        assert trailers.get("grpc-status") == "4", trailers
        return t, urllib.parse.unquote(trailers.get("grpc-message", ""))

    def close(self):
        self._stop.set()
        self.thread.join(5)
        self.sock.close()


def test_a_render_image_client_that_takes_no_answer_is_ended(stores, procs):
    """RenderImage's answer goes out after the handler has returned, and the node's server
    thread waits for that send. A client that answers pings (so keepalive keeps it) but gives
    the answer no flow-control window held that thread for as long as it stayed connected; with
    --write-stall-timeout-ms 2000 the node cancels the call 2 s after its handler returned: the
    raw HTTP/2 client sees trailers with grpc-status 4 (DEADLINE_EXCEEDED) naming the option,
    its connection stays up, other calls go on, and the node logs it once. The same raw client,
    opening its window, gets the whole image (grpc-status 0), and so does gvx_client."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--max-sessions", "1", "--write-stall-timeout-ms", "2000")
    window = 16
    req = pb.RenderImageRequest(volume_id="ct_a", encoding=pb.IMAGE_ENCODING_PNG)
    req.view.CopyFrom(render.make_view(size=(512, 512)))
    reader = RawUnaryCall(rn.addr, req, window, read=True)
    try:
        assert reader.wait(reader.ended, 60), "no answer to the raw RenderImage in 60 s"
        assert reader.trailers() is not None, (reader.headers, reader.reset, reader.gone)
        assert reader.trailers()[1].get("grpc-status") == "0", reader.headers
        answer = pb.RenderImageResponse.FromString(reader.data[5:])
        assert int.from_bytes(reader.data[1:5], "big") == len(reader.data) - 5
        assert (answer.frame.width, answer.frame.height) == (512, 512) and answer.frame.converged
        assert len(reader.data) > 100 * window  # far more than the window the other one gives
    finally:
        reader.close()
    stalled = RawUnaryCall(rn.addr, req, window, read=False)
    rc = render.connect(rn.addr, timeout=30)
    try:
        # The answer's headers go out with its first bytes, once the handler has returned.
        assert stalled.wait(lambda: stalled.headers or stalled.ended(), 60), "no answer in 60 s"
        t_returned = stalled.headers[0][0]
        ended = stalled.wait(stalled.ended, 15)
        assert ended, (f"the node did not end, within 15 s of its handler's return, a RenderImage "
                       f"call whose answer the client takes no more of ({len(stalled.data)} bytes "
                       f"taken, {stalled.pings} pings answered)")
        t_end, why = stalled.deadline_exceeded()
        assert "--write-stall-timeout-ms" in why and "2000 ms" in why, why
        assert t_end - t_returned >= 1.9, t_end - t_returned  # not before the bound
        assert len(stalled.data) <= window
        # The node cancelled the call, not the connection, and its thread is free: other calls
        # go on while the client stays connected (and answers pings).
        rgba, _ = rc.render_image("ct_b", size=(64, 64))
        assert rgba.shape == (64, 64, 4)
        assert stalled.gone is None, stalled.gone
    finally:
        stalled.close()
        rc.close()
    # The line is written when gRPC destroys the call, which may come just after the trailers.
    wait_for_log(rn, "a RenderImage answer could not be sent for 2000 ms")
    log = rn.stderr()
    assert log.count("a RenderImage answer could not be sent for 2000 ms") == 1, log


def test_an_open_whose_answer_never_reaches_its_client_holds_no_session(stores, procs):
    """OpenSession's answer goes out after its handler has returned. A client whose deadline
    passes after the handler's own check of it (test_an_open_whose_client_gave_up_holds_no_
    session) but before the answer is sent never learns the session's id, and the session held
    a slot until --session-idle-s (600 s). That moment is made certain here rather than left to
    timing: a raw HTTP/2 client gives the answer no flow-control window, so the send waits until
    the call's 5 s deadline passes and gRPC ends the call. The node then frees the session at
    once (one log line naming why), and under --max-sessions 1 another client opens one."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--max-sessions", "1")
    rc = render.connect(rn.addr, timeout=30)
    rc.render_image("ct_a", size=(32, 32))  # loaded: the open's handler takes milliseconds
    raw = RawUnaryCall(rn.addr, pb.OpenSessionRequest(volume_id="ct_a"), 0, read=False,
                       method="OpenSession", timeout="5S")
    try:
        assert raw.wait(raw.ended, 30), "the call did not end at its deadline"
        assert raw.data == b"", raw.data  # nothing of the answer reached the client
        log = wait_for_log(rn, "session on ct_a closed (its answer did not reach its client")
        assert "session opened on ct_a, 1 open" in log, log
        assert "session on ct_a closed (its answer did not reach its client" in log, log
        assert "gave up before the session was opened" not in log, log  # the handler's check passed
    finally:
        raw.close()
    with rc.open_session("ct_b") as s:  # the slot is free again
        assert list(s.info.volume.dims) == [64, 48, 40]
    rc.close()


def _health_check_request():
    from grpc_health.v1 import health_pb2

    return health_pb2.HealthCheckRequest(service="gvx.render.v1.Render")


@pytest.mark.parametrize("method, request_of", [
    ("OpenSession", lambda: pb.OpenSessionRequest(volume_id="ct_a")),
    ("ListVolumes", lambda: brickstore.pb.ListVolumesRequest()),
    ("CloseSession", lambda: pb.CloseSessionRequest(session_id="0" * 32)),
    ("grpc.health.v1.Health/Check", _health_check_request),
])
def test_a_unary_client_that_takes_no_answer_and_sets_no_deadline_is_ended(stores, procs,
                                                                          method, request_of):
    """--write-stall-timeout-ms bounded only RenderImage's answer (test_a_render_image_client_
    that_takes_no_answer_is_ended). Every unary answer is sent after its handler has returned,
    and even CloseSession's empty one is 5 bytes of DATA that flow control holds back: a client
    that gives the answer no window and sets no deadline held the call (for the synchronous
    methods, a server thread) for as long as it stayed connected, answering pings. The node now
    ends each such call once its answer has waited the bound: trailers with grpc-status 4
    (DEADLINE_EXCEEDED) naming the method and the option, its connection left up, one log
    line. An OpenSession so ended frees the session it opened (its client never got the id):
    under --max-sessions 1 another client opens one."""
    brickstore_proc, node = procs
    bs = brickstore_proc(stores)
    rn = node(bs.addr, "--max-sessions", "1", "--write-stall-timeout-ms", "1000")
    rc = render.connect(rn.addr, timeout=30)
    rc.render_image("ct_a", size=(32, 32))  # loaded: the open's handler takes milliseconds
    raw = RawUnaryCall(rn.addr, request_of(), 0, read=False, method=method)
    try:
        ended = raw.wait(raw.ended, 30)
        assert ended, (f"the node did not end the {method} call whose client takes none of its "
                       f"answer ({raw.pings} pings answered)")
        _, why = raw.deadline_exceeded()
        assert f"the {method} answer could not be sent for 1000 ms" in why, why
        assert "--write-stall-timeout-ms" in why, why
        assert raw.data == b"", raw.data  # nothing of the answer reached the client
        assert raw.gone is None, raw.gone  # the call was ended, not the connection
        line = f" {method} answer could not be sent for 1000 ms (its client reads nothing)"
        log = wait_for_log(rn, line)
        assert log.count(line) == 1, log
        if method == "OpenSession":
            log = wait_for_log(rn, "session on ct_a closed (its answer did not reach its client")
            assert "session opened on ct_a, 1 open" in log, log
            assert "session on ct_a closed (its answer did not reach its client" in log, log
    finally:
        raw.close()
    with rc.open_session("ct_b") as s:  # the one session slot is free
        assert list(s.info.volume.dims) == [64, 48, 40]
    rc.close()


def test_a_stream_that_sends_no_view_and_reads_nothing_is_ended(stores, procs):
    """An Interact stream whose first ViewUpdate does not come within --first-view-timeout-ms
    gets its status in a last frame, written without a bound: a client that sends nothing and
    gives the stream no flow-control window blocked that write, and held the stream's server
    thread (one of the 2 x --max-sessions), for as long as it stayed connected. The write is now
    bounded as every frame's is: --write-stall-timeout-ms later the stream ends with
    DEADLINE_EXCEEDED naming both options, one log line, and other streams go on."""
    brickstore_proc, node = procs
    bs = brickstore_proc(stores)
    rn = node(bs.addr, "--max-sessions", "1", "--first-view-timeout-ms", "500",
              "--write-stall-timeout-ms", "1000")
    raw = RawUnaryCall(rn.addr, None, 0, read=False, method="Interact")
    try:
        ended = raw.wait(raw.ended, 30)
        assert ended, (f"the node did not end a stream that sent nothing and reads nothing "
                       f"({raw.pings} pings answered)")
        _, why = raw.deadline_exceeded()
        assert "no ViewUpdate came within 500 ms" in why and "--first-view-timeout-ms" in why, why
        assert "could not be sent for 1000 ms" in why and "--write-stall-timeout-ms" in why, why
        assert raw.data == b"", raw.data
        assert raw.gone is None, raw.gone
        line = "an Interact stream sent no ViewUpdate in 500 ms, and its last frame could not"
        log = wait_for_log(rn, line)
        assert log.count(line) == 1, log
    finally:
        raw.close()
    rc = render.connect(rn.addr, timeout=30)
    try:
        with rc.open_session("ct_b") as s:
            s.set_view(size=(32, 32))
            stream_until_converged(s)
    finally:
        rc.close()


# A viewer that opens a session, streams one view to convergence, says so and then stays
# connected with its stream open and quiet (as a viewer looking at a converged image).
QUIET_VIEWER = """
import sys, time
from gvx_client import render
rc = render.connect(sys.argv[1], timeout=30)
s = rc.open_session("ct_a")
s.set_view(size=(48, 48))
for f in s.frames(timeout=30):
    if f.converged:
        break
print("converged", flush=True)
time.sleep(120)
"""


def test_keepalive_finds_a_peer_that_stopped_answering(stores, procs):
    """A client process stopped with SIGSTOP keeps its TCP connection (the kernel still ACKs)
    but answers no HTTP/2 ping, as a host that vanished without closing: the node's keepalive
    (here --keepalive-time-ms 1000, --keepalive-timeout-ms 2000) drops the connection, which
    ends the stream and frees the session, well within 10 s. While the client runs, its quiet
    stream outlives many keepalive periods (it answers the pings)."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--max-sessions", "1", "--keepalive-time-ms", "1000",
              "--keepalive-timeout-ms", "2000")
    viewer = subprocess.Popen([sys.executable, "-c", QUIET_VIEWER, rn.addr], stdout=subprocess.PIPE,
                              text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "client")})
    rc = render.connect(rn.addr, timeout=20)
    try:
        ready, _, _ = select.select([viewer.stdout], [], [], 60)
        assert ready and viewer.stdout.readline().strip() == "converged"
        time.sleep(4)  # four keepalive periods, answered
        with pytest.raises(grpc.RpcError) as e:
            rc.open_session("ct_b")
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "session on ct_a closed" not in rn.stderr()
        viewer.send_signal(signal.SIGSTOP)
        t = open_when_free(rc, "ct_b", timeout=10)
        assert t is not None, "the stopped client's session was not freed"
        t.close()
    finally:
        viewer.kill()
        viewer.wait(10)
        viewer.stdout.close()
    assert "session on ct_a closed (client gone)" in rn.stderr()
    rc.close()


def test_a_session_streams_again_after_its_stream_ends(node):
    """Session.set_view after the session's stream has ended opens a new stream on the same
    session (the session outlives its streams): after end_stream, after a bad view (which ends
    the stream with INVALID_ARGUMENT, not the session), and when views are sent while a
    half-closed stream is still finishing (they wait for the next stream)."""
    bs, rn, rc = node
    with rc.open_session("ct_a") as s:
        first = s.set_view(size=(48, 48), view="anterior")
        s.end_stream()
        got = list(s.frames(timeout=30))
        assert got[-1].converged and {f.sequence for f in got} == {first}
        assert list(s.frames(timeout=30)) == []  # that stream is over
        second = s.set_view(size=(48, 48), view="left")
        got = stream_until_converged(s)
        assert {f.sequence for f in got} == {second}
        # A bad view on the open stream ends it; the next view opens another.
        s.send_raw(pb.ViewUpdate(session_id=s.session_id, width=48, height=48, mode=42))
        with pytest.raises(grpc.RpcError) as e:
            list(s.frames(timeout=30))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        third = s.set_view(size=(48, 48), view="right")
        got = stream_until_converged(s)
        assert {f.sequence for f in got} == {third}
        # The same with a bad first view of a stream.
        s.end_stream()
        assert list(s.frames(timeout=30)) == []
        s.send_raw(pb.ViewUpdate(session_id=s.session_id, width=48, height=48, mode=42))
        with pytest.raises(grpc.RpcError) as e:
            list(s.frames(timeout=30))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        # Views sent while a half-closed stream still runs go out on the next stream.
        a = s.set_view(size=(48, 48), view="superior")
        s.end_stream()
        b = s.set_view(size=(48, 48), view="inferior")
        s.end_stream()
        one, two = list(s.frames(timeout=30)), list(s.frames(timeout=30))
        assert one[-1].converged and {f.sequence for f in one} == {a}
        assert two[-1].converged and {f.sequence for f in two} == {b}
        assert two[0].number > one[-1].number  # frame numbers go on over the session's streams


def test_a_session_closes_after_its_client_did(node):
    """Session.close (and so its ``with`` block's end) after the RenderClient's close raised
    grpc's ValueError ("Cannot invoke RPC on closed channel!"); a second close went the same."""
    bs, rn, rc = node
    c = render.connect(rn.addr, timeout=30)
    s = c.open_session("ct_a")
    s.set_view(size=(32, 32))
    c.close()
    s.close()
    s.close()
    assert rc.render_image("ct_a", size=(16, 16))[0].shape == (16, 16, 4)


def test_a_node_the_brick_store_refuses_answers_unavailable(stores, procs, tmp_path):
    """A brick store that requires a token and a node started without --brickstore-token-file:
    viewers get UNAVAILABLE ("render node cannot authenticate to the brick store"), as for a
    brick store that is down, not UNAUTHENTICATED (their own token is fine) or INTERNAL. With
    the token the same stack serves."""
    brickstore, node = procs
    tok = tmp_path / "bs-token"
    tok.write_text(TOKEN + "\n")
    bs = brickstore(stores, 0, "--token-file", tok)
    rn = node(bs.addr)
    rc = render.connect(rn.addr, timeout=20)
    for call in (rc.list_volumes, lambda: rc.open_session("ct_a"),
                 lambda: rc.render_image("ct_a", size=(32, 32))):
        with pytest.raises(grpc.RpcError) as e:
            call()
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE, e.value
        assert "cannot authenticate to the brick store" in e.value.details()
    rc.close()
    good = node(bs.addr, "--brickstore-token-file", tok)
    assert_serves_the_three_volumes(render.connect(good.addr, timeout=30))
    assert TOKEN not in rn.stderr() + good.stderr()


def test_slice_vectors_with_huge_components(value_node):
    """Slice vectors are directions: a normal (0, 0, 1e300) and an up (0, 1e300, 0) give the
    same plane as (0, 0, 1) and (0, 1, 0) (their length used to overflow to inf, and the render
    failed with INTERNAL). An origin at z = 1e300, where no camera can be placed, is
    INVALID_ARGUMENT, not a failed render."""
    rn, rc = value_node
    c = [VALUE_ORIGIN[i] + (VALUE_DIMS[i] - 1) / 2 for i in range(3)]

    def view(normal, up, origin=c):
        vec = lambda v: pb.Vec3(x=v[0], y=v[1], z=v[2])  # noqa: E731
        return pb.ViewUpdate(width=40, height=32, mode=pb.RENDER_MODE_SLICE, slice=pb.Slice(
            origin=vec(origin), normal=vec(normal), up=vec(up)))

    unit, _ = rc.render_image("val_u16", view((0, 0, 1), (0, 1, 0)), pixel_format="float32")
    huge, _ = rc.render_image("val_u16", view((0, 0, 1e300), (0, 1e300, 0)), pixel_format="float32")
    assert np.isfinite(unit).mean() > 0.1  # the plane through the volume, framed with room
    np.testing.assert_array_equal(huge, unit)
    far = [c[0], c[1], 1e300]
    for v in (view((0, 0, 1e300), (0, 1e300, 0), far), view((0, 0, 1), (0, 1, 0), far)):
        with pytest.raises(grpc.RpcError) as e:
            rc.render_image_frame("val_u16", v)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value
        # On a stream as well: the view is refused with its status, not a failed render.
        with rc.open_session("val_u16") as s:
            s.set_view(v)
            with pytest.raises(grpc.RpcError) as e:
                list(s.frames(timeout=30))
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value
    assert "render failed" not in rn.stderr()


def test_snap_cli_exits_3_with_the_newest_frame_when_it_cannot_converge(stores, procs, tmp_path):
    """A node whose brick cache cannot hold the view never converges it: `python -m gvx_client
    snap` then writes the newest frame the node had at --timeout, at the asked size, and exits
    3 (as gvx-snap does), instead of failing with DEADLINE_EXCEEDED."""
    brickstore, node = procs
    bs = brickstore(stores)
    rn = node(bs.addr, "--cache-gb", "0.00002", "--max-volumes", "1", "--host-cache-gb", "0")
    out = tmp_path / "nc.png"
    r = snap_cli(rn, "ct_a", out, "--size", "300x280", "--timeout", "4")
    assert r.returncode == 3, r.stderr
    assert "NOT converged" in r.stderr
    img = np.asarray(Image.open(out))
    assert img.shape[:2] == (280, 300)
    assert img[..., :3].max() > 0  # coarse, not empty


def test_a_busy_brick_store_is_not_unreachable(stores, procs):
    """A brick store whose stream slots (--max-streams) are all taken answers the node's
    fetches with RESOURCE_EXHAUSTED. That is busy, not gone: the node stays connected (frames
    say brickstore_connected), logs the real code at most every 10 s instead of flapping
    "unreachable"/"connected" lines, asks again, and converges once the slots are free."""
    from gvx_client import brickstore as bsc
    from gvx_client._proto import brickstore_pb2 as bpb

    brickstore, node = procs
    bs = brickstore(stores, 0, "--max-streams", "2")
    rn = node(bs.addr)
    # Two FetchBricks streams read no further than their first payload (uncompressed bricks,
    # far more than any flow control window) hold both slots.
    store = bsc.connect(bs.addr)
    keys = [bpb.BrickKey(level=0, x=i % 4, y=(i // 4) % 4, z=(i // 16) % 4) for i in range(4096)]
    held = []
    rc = render.connect(rn.addr, timeout=30)
    try:
        for _ in range(2):
            held.append(store.stub.FetchBricks(bpb.FetchBricksRequest(volume_id="ct_c", keys=keys),
                                               timeout=120))
            assert next(held[-1]).ordinal == 0  # admitted
        with pytest.raises(grpc.RpcError) as e:
            list(store.stub.FetchBricks(bpb.FetchBricksRequest(volume_id="ct_c", keys=keys[:1]),
                                        timeout=10))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        s = rc.open_session("ct_a")
        s.set_view(size=SIZE, view="anterior", quality=2.0)
        frames = s.frames(timeout=30)
        assert "brick store busy (RESOURCE_EXHAUSTED)" in wait_for_log(rn, "brick store busy")
        f = next(f for f in frames if f.stats.misses > 0)  # sent after a refused fetch
        assert f.stats.brickstore_connected and not f.converged
    finally:
        for h in held:
            h.cancel()
    stream_until_converged(s, timeout=60)
    s.close()
    rc.close()
    store.close()
    log = rn.stderr()
    assert "unreachable" not in log, log
    assert log.count("gvx-render: brick store connected") == 1, log  # at start only
