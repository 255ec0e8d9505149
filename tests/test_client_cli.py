"""``python -m gvx_client snap``'s input handling, held to gvx-snap's: bad input exits 2 with a
one-line reason (stderr's last line), writes no file and never reaches the render node. The
node here is a bare listening socket that no one accepts on, so a test also sees whether the
CLI connected. Rendering through a real node is tested in test_render_service.py
(test_snap_cli_*)."""

import os
import socket
import stat
import subprocess
import sys

import pytest

from conftest import ROOT
from gvx_client.__main__ import parse_snap


class Listener:
    """A loopback port that is listened on but never accepted: a connection stays queued, so
    ``connected()`` tells whether anything connected to it."""

    def __init__(self):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.addr = "127.0.0.1:%d" % self.sock.getsockname()[1]

    def connected(self) -> bool:
        self.sock.setblocking(False)
        try:
            conn, _ = self.sock.accept()
        except BlockingIOError:
            return False
        conn.close()
        return True


@pytest.fixture
def listener():
    lst = Listener()
    yield lst
    lst.sock.close()


def cli(tmp_path, listener, *args, output="out.png"):
    """Runs the CLI in tmp_path with a short --timeout (a bad check would fail fast, not hang)."""
    return subprocess.run([sys.executable, "-m", "gvx_client", "snap", "--render", listener.addr,
                           "--volume", "ct_a", "-o", str(output), "--size", "32x32",
                           "--timeout", "3", *[str(a) for a in args]],
                          cwd=tmp_path, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(ROOT / "client")})


def assert_usage_error(r, tmp_path, listener, *words, files=()):
    """Exit 2, a last line on stderr holding every one of `words` (argparse puts its usage
    above it), no traceback, no new file, no connection."""
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and r.stderr.strip(), r.stderr
    last = r.stderr.strip().splitlines()[-1]
    for w in words:
        assert w in last, (w, r.stderr)
    assert sorted(os.listdir(tmp_path)) == sorted(files)
    assert not listener.connected()


@pytest.mark.parametrize("width", ["0", "-5", "-1e3", "-0.0"])
def test_cli_window_must_be_positive(tmp_path, listener, width):
    r = cli(tmp_path, listener, "--window", width)
    assert_usage_error(r, tmp_path, listener, "--window must be > 0")
    r = cli(tmp_path, listener, "--window", width, "--level", "40")
    assert_usage_error(r, tmp_path, listener, "--window must be > 0")


def test_cli_level_needs_window(tmp_path, listener):
    r = cli(tmp_path, listener, "--level", "40")
    assert_usage_error(r, tmp_path, listener, "--level needs --window")


@pytest.mark.parametrize("quality", ["0", "-1", "-2e-1"])
def test_cli_quality_must_be_positive(tmp_path, listener, quality):
    """The protocol reads quality 0 as 1.0, so it must be refused here, as gvx-snap does."""
    r = cli(tmp_path, listener, "--quality", quality)
    assert_usage_error(r, tmp_path, listener, "--quality must be > 0")


NUMBER_OPTIONS = ["--level", "--window", "--iso", "--slab", "--quality", "--near", "--far",
                  "--ortho-height", "--timeout"]


@pytest.mark.parametrize("option", NUMBER_OPTIONS)
@pytest.mark.parametrize("value", ["-1e3", "-1E+3", "-1000.", "-.1e4", "-1000"])
def test_cli_negative_numbers_parse(option, value):
    """Every number option reads a negative number in any of float's spellings as its value,
    not as an option (argparse alone takes "-1e3" for one), with or without "="."""
    for argv in ([option, value], [f"{option}={value}"]):
        args = parse_snap(["--render", "h:1", "--volume", "v", "-o", "o.png", *argv])
        assert getattr(args, option[2:].replace("-", "_")) == -1000.0, argv


def test_cli_negative_level_reaches_the_node(tmp_path, listener):
    """--level -1e3 passes every check and the CLI goes on to call the node (which here never
    answers: DEADLINE_EXCEEDED, exit 1)."""
    r = cli(tmp_path, listener, "--window", "10", "--level", "-1e3", "--timeout", "1")
    assert r.returncode == 1 and "DEADLINE_EXCEEDED" in r.stderr, r.stderr
    assert listener.connected()
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("option", NUMBER_OPTIONS)
@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "1e999", "12mm", ""])
def test_cli_refuses_non_finite_numbers(tmp_path, listener, option, value):
    r = cli(tmp_path, listener, option, value)
    assert_usage_error(r, tmp_path, listener, option, "wants a number")


@pytest.mark.parametrize("options", [["--token-file"], ["--tls-ca"],
                                     ["--tls-client-cert", "--tls-client-key"]])
@pytest.mark.parametrize("bad", ["missing", "folder"])
def test_cli_unreadable_files(tmp_path, listener, options, bad):
    """A missing or unreadable token, CA, client certificate or key file is a usage error
    naming the option and the path, found before connecting."""
    good = tmp_path / "good.pem"
    good.write_text("not-really-pem\n")
    path = tmp_path / ("nothing-here" if bad == "missing" else "a-folder")
    files = ["good.pem"] + (["a-folder"] if bad == "folder" else [])
    if bad == "folder":
        path.mkdir()
    for option in options:
        args = [option, path]
        if options == ["--tls-client-cert", "--tls-client-key"]:
            other = options[1 - options.index(option)]
            args += [other, good]
        r = cli(tmp_path, listener, *args)
        why = "No such file" if bad == "missing" else "Is a directory"
        assert_usage_error(r, tmp_path, listener, option, str(path), why, files=files)


def test_cli_empty_or_binary_token_file(tmp_path, listener):
    (tmp_path / "empty").write_text("\n")
    (tmp_path / "binary").write_bytes(b"\xff\xfe\x00tok\n")
    r = cli(tmp_path, listener, "--token-file", tmp_path / "empty")
    assert_usage_error(r, tmp_path, listener, "--token-file", "empty", "no token",
                       files=["empty", "binary"])
    r = cli(tmp_path, listener, "--token-file", tmp_path / "binary")
    assert_usage_error(r, tmp_path, listener, "--token-file", "binary", "not a text file",
                       files=["empty", "binary"])


def test_cli_output_folder_must_exist(tmp_path, listener):
    """-o (or --depth) into a folder that does not exist, or onto a folder, is refused before
    anything is rendered or written."""
    r = cli(tmp_path, listener, output=tmp_path / "no-such" / "out.png")
    assert_usage_error(r, tmp_path, listener, "-o", "output folder does not exist")
    r = cli(tmp_path, listener, "--depth", tmp_path / "no-such" / "d.raw")
    assert_usage_error(r, tmp_path, listener, "--depth", "output folder does not exist")
    (tmp_path / "dir").mkdir()
    r = cli(tmp_path, listener, output=tmp_path / "dir")
    assert_usage_error(r, tmp_path, listener, "-o", "is a folder", files=["dir"])


@pytest.mark.parametrize("size", ["64x64junk", "+64x64", " 64x64", "64x64x2", "64X"])
def test_cli_size_is_digits_only(tmp_path, listener, size):
    """As gvx-snap: --size is WxH in digits, nothing more (int() took "+64" and " 64")."""
    assert_usage_error(cli(tmp_path, listener, "--size", size), tmp_path, listener, "--size")


def test_cli_view_and_camera_together_are_refused(tmp_path, listener):
    r = cli(tmp_path, listener, "--view", "left", "--camera", "0,-500,0,0,0,0,0,0,1")
    assert_usage_error(r, tmp_path, listener, "--view", "--camera")


def test_cli_second_clip_plane_is_refused(tmp_path, listener):
    """argparse kept the last one silently; the renderer has one plane."""
    r = cli(tmp_path, listener, "--clip-plane", "0,0,1,0", "--clip-plane", "1,0,0,5")
    assert_usage_error(r, tmp_path, listener, "--clip-plane")


@pytest.mark.parametrize("option, value", [
    ("--clip-box", "nan,0,0,10,10,10"), ("--clip-box", "0,0,0,inf,10,10"),
    ("--clip-plane", "0,0,1,nan"), ("--camera", "inf,-500,0,0,0,0,0,0,1")])
def test_cli_non_finite_numbers_are_refused(tmp_path, listener, option, value):
    """As gvx-snap: nan and inf are not coordinates (the node answered INVALID_ARGUMENT, exit 1)."""
    assert_usage_error(cli(tmp_path, listener, option, value), tmp_path, listener, option)


def test_cli_output_that_is_not_a_regular_file_is_kept(tmp_path, listener):
    """-o or --depth onto a FIFO (or a device: -o /dev/null run as root) was replaced by the
    rename with a regular file; it is refused and left as it is."""
    os.mkfifo(tmp_path / "fifo.png")
    r = cli(tmp_path, listener, output=tmp_path / "fifo.png")
    assert_usage_error(r, tmp_path, listener, "-o", "not a regular file", files=["fifo.png"])
    r = cli(tmp_path, listener, "--depth", tmp_path / "fifo.png")
    assert_usage_error(r, tmp_path, listener, "--depth", "not a regular file", files=["fifo.png"])
    assert stat.S_ISFIFO(os.stat(tmp_path / "fifo.png").st_mode)


@pytest.mark.parametrize("depth, fmt", [("out.png", "rgb"), ("./out.png", "rgb"),
                                        ("out.png.json", "gray16"), ("out", "rgb")])
def test_cli_depth_may_not_overwrite_the_image(tmp_path, listener, depth, fmt):
    """--depth naming -o, or -o's .json, wrote raw depth over it; refused, as gvx-snap refuses
    it. (--depth out's sidecar out.json is no output's name: that one goes ahead.)"""
    r = cli(tmp_path, listener, "--depth", depth, "--mode", "mip", "--format", fmt,
            "--timeout", "1")
    if depth == "out":
        assert r.returncode == 1 and "DEADLINE_EXCEEDED" in r.stderr, r.stderr
        return
    assert_usage_error(r, tmp_path, listener, "--depth", "would overwrite")


@pytest.mark.parametrize("output, fmt, want", [
    ("x.ppm", "rgb", "*.png"), ("x.jpg", "rgb", "*.png"), ("noext", "rgb", "*.png"),
    ("x.npy", "gray16", "*.png"), ("f.png", "float32", "*.npy")])
def test_cli_output_name_says_what_is_written(tmp_path, listener, output, fmt, want):
    """-o x.ppm or x.jpg got a PNG under that name, and --format float32 -o f.png a .npy."""
    r = cli(tmp_path, listener, "--mode", "mip", "--format", fmt, output=output)
    assert_usage_error(r, tmp_path, listener, "-o", want)


@pytest.mark.parametrize("timeout", ["1e10", "86401"])
def test_cli_timeout_at_most_a_day(tmp_path, listener, timeout):
    """A --timeout of 1e10 s overflowed gRPC's deadline: the call failed at once (exit 1)."""
    r = cli(tmp_path, listener, "--timeout", timeout)
    assert_usage_error(r, tmp_path, listener, "--timeout", "at most 86400")


def test_cli_token_must_be_printable_ascii(tmp_path, listener):
    """A token that gRPC cannot send as a header value (non-ASCII, a control character) is a
    usage error naming the token file, found before connecting; it used to be exit 1 with
    "INTERNAL: Invalid metadata" under a log line of gRPC's. The clients refuse it at connect."""
    from gvx_client import brickstore, render

    (tmp_path / "accents").write_text("t\u00f6k\u00e9n-0123456789abcdef\n")
    (tmp_path / "control").write_bytes(b"tok\x01en-0123456789abcdef\n")
    files = ["accents", "control"]
    for name, char in (("accents", "'\u00f6'"), ("control", "'\\x01'")):
        r = cli(tmp_path, listener, "--token-file", tmp_path / name)
        assert_usage_error(r, tmp_path, listener, "--token-file", name, f"the token holds {char}",
                           "printable ASCII", files=files)
        assert "Invalid metadata" not in r.stderr, r.stderr
    for connect in (brickstore.connect, render.connect):
        with pytest.raises(ValueError, match="only printable ASCII"):
            connect(listener.addr, token="t\u00f6ken")
        connect(listener.addr, token="good-token 0123456789~").close()


@pytest.mark.parametrize("addr", ["127.0.0.1:99999", "127.0.0.1:0", "127.0.0.1:", "127.0.0.1",
                                  ":50052", "", "127.0.0.1:5e3", "127.0.0.1:+80"])
def test_cli_render_address_wants_a_port(tmp_path, listener, addr):
    """--render is HOST:PORT with a port from 1 to 65535, checked before connecting: gRPC
    connected ":99999" to port 34463 (modulo 65536), and "" failed as UNKNOWN with exit 1."""
    r = subprocess.run([sys.executable, "-m", "gvx_client", "snap", "--render", addr,
                        "--volume", "ct_a", "-o", "out.png", "--timeout", "3"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": str(ROOT / "client")})
    assert_usage_error(r, tmp_path, listener, "--render", "HOST:PORT")


@pytest.mark.parametrize("addr", ["127.0.0.1:50052", "localhost:1", "[::1]:65535",
                                  "unix:/tmp/gvx.sock", "dns:///localhost:50052"])
def test_cli_render_address_forms(addr):
    assert parse_snap(["--render", addr, "--volume", "v", "-o", "o.png"]).render == addr


@pytest.mark.parametrize("sidecar, args", [
    ("out.png.json", ["--mode", "mip", "--format", "gray16"]),
    ("d.raw.json", ["--depth", "d.raw"])])
@pytest.mark.parametrize("kind", ["folder", "fifo"])
def test_cli_sidecar_that_cannot_be_replaced_is_refused(tmp_path, listener, sidecar, args, kind):
    """A .json sidecar (of -o with --format gray16/float32, or of --depth) that is a folder
    failed only at its rename, after the image had replaced -o: exit 1 saying "nothing
    written" with out.png there; a FIFO was replaced by a file. Refused before connecting, as
    -o and --depth are."""
    if kind == "folder":
        (tmp_path / sidecar).mkdir()
    else:
        os.mkfifo(tmp_path / sidecar)
    r = cli(tmp_path, listener, *args)
    assert_usage_error(r, tmp_path, listener, "sidecar", sidecar, files=[sidecar])
