"""The brick store server end to end: the real gvx-brickstore process on a free loopback port,
serving stores made by gvx-phantom + gvx-prefilter, checked against ``gvx_client.store.Store``
reading the same files (an independent reader). Covers listing, geometry, in-order fetches
with bytes equal to the file's (mean, max and min pyramids; the mean-only index older clients
get), health, error codes, the stream cap (GetBrickIndex included), the send and receive
limits (stores with too large bricks, --max-keys), path traversal, hot-added stores, temp
files, a store replaced under its id (header_crc32c, expect_header_crc32c), the start-up
security policy, TLS + bearer tokens, and that tokens never reach the log.
Every server is killed at the end of its test; every call has a deadline."""

import os
import random
import re
import shutil
import struct
import time
from pathlib import Path

import grpc
import numpy as np
import pytest

from conftest import Proc, phantom_store, run, self_signed, self_signed_pem, tool
from gvx_client import brickstore
from gvx_client.store import Store, crc32c
from test_store_numpy import zstd_frame_declaring

TOKEN = "s3cr3t-token-0123456789abcdef"


class Server(Proc):
    """One gvx-brickstore process; stderr goes to a file so tests can read the log."""

    def __init__(self, root, *args, expect_start=True):
        argv = [tool("gvx-brickstore"), "--root", str(root)]
        if not any(str(a) == "--listen" for a in args):
            argv += ["--listen", "127.0.0.1:0"]
        log = Path(root).parent / f"server-{os.getpid()}-{time.monotonic_ns()}.log"
        super().__init__(argv + list(args), log, expect_start=expect_start)


@pytest.fixture
def server_factory():
    servers = []

    def make(root, *args, **kw):
        s = Server(root, *args, **kw)
        servers.append(s)
        return s

    yield make
    for s in servers:
        s.stop()


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """A root with a zstd and an uncompressed store, and a valid store outside the root."""
    work = tmp_path_factory.mktemp("brickstore")
    root = work / "root"
    root.mkdir()
    src = work / "src"
    src.mkdir()
    z = phantom_store(src, "ct_z", codec="zstd")
    n = phantom_store(src, "ct_n", codec="none", dims=(64, 48, 40))
    shutil.copy(z, root / "ct_z.gvx")
    shutil.copy(n, root / "ct_n.gvx")
    shutil.copy(z, work / "outside.gvx")  # reachable only by traversal
    return root


@pytest.fixture
def served(stores, server_factory):
    s = server_factory(stores, "--max-keys", 64)
    c = brickstore.connect(s.addr, timeout=10)
    yield s, c
    c.close()


def all_keys(store):
    keys = []
    for l, lv in enumerate(store.levels):
        for z in range(lv.bricks[2]):
            for y in range(lv.bricks[1]):
                for x in range(lv.bricks[0]):
                    keys.append((l, x, y, z))
    return keys


def test_list_volumes(served, stores):
    _, c = served
    vols = c.list_volumes()
    assert [v.volume_id for v in vols] == ["ct_n", "ct_z"]
    for v in vols:
        st = Store(str(stores / f"{v.volume_id}.gvx"))
        assert tuple(v.dims) == st.dims
        assert v.brick_count == st.bricks_per_variant
        assert v.variants == st.variants == 3
        assert v.num_levels == st.num_levels
        assert v.file_bytes == (stores / f"{v.volume_id}.gvx").stat().st_size
        assert v.modality == st.meta["modality"] == "CT"  # from the store's metadata


@pytest.mark.parametrize("vid", ["ct_z", "ct_n"])
def test_get_volume_matches_store(served, stores, vid):
    _, c = served
    st = Store(str(stores / f"{vid}.gvx"))
    v = c.get_volume(vid)
    assert v.dims == st.dims and v.dtype == st.dtype
    assert v.brick_size == st.brick_size == 16 and v.apron == st.apron
    np.testing.assert_array_equal(v.patient_matrix, st.patient_matrix)
    assert [(l.dims, l.bricks, l.first) for l in v.levels] == \
           [(l.dims, l.bricks, l.first) for l in st.levels]
    assert v.entries.tobytes() == st.entries.tobytes()
    assert (v.value_min, v.value_max) == (st.value_min, st.value_max)
    assert (v.window_center, v.window_width) == (st.window_center, st.window_width)
    import json
    assert json.loads(v.metadata_json) == st.meta
    assert v.decoded_brick_bytes == st.side ** 3 * st.dtype.itemsize
    import struct
    with open(stores / f"{vid}.gvx", "rb") as f:
        slope, intercept = struct.unpack_from("<2d", f.read(512), 248)
    assert (v.rescale_slope, v.rescale_intercept) == (slope or 1.0, intercept)
    assert v.variants == 3 and len(v.entries) == 3 * v.brick_count
    # The chunked index path returns the same bytes.
    chunks = c.stub.GetBrickIndex(
        brickstore.pb.GetBrickIndexRequest(volume_id=vid, all_variants=True), timeout=10)
    assert b"".join(ch.index_entries for ch in chunks) == st.entries.tobytes()
    # A client that knows no variants gets what it always got: brick_count mean entries, with
    # their CRC.
    mean = st.entries[: st.bricks_per_variant].tobytes()
    old = c.get_volume_message(vid)
    assert not old.all_variants and old.index_entries == mean
    assert old.index_crc32c == crc32c(mean) and old.brick_count * 32 == len(mean)
    chunks = c.stub.GetBrickIndex(brickstore.pb.GetBrickIndexRequest(volume_id=vid), timeout=10)
    assert b"".join(ch.index_entries for ch in chunks) == mean
    assert c.get_volume_message(vid, all_variants=True).index_crc32c == crc32c(st.entries.tobytes())


@pytest.mark.parametrize("vid", ["ct_z", "ct_n"])
def test_fetch_in_order_bytes_as_stored(served, stores, vid):
    _, c = served
    path = stores / f"{vid}.gvx"
    st = Store(str(path))
    vol = c.get_volume(vid)
    keys = all_keys(st)
    random.Random(3).shuffle(keys)
    keys = keys[:60] + keys[:4]  # duplicates are served again, in place
    got = list(c.fetch_bricks(vid, keys))
    assert [g[0] for g in got] == keys
    raw = path.read_bytes()
    n_payload = 0
    for key, codec, data in got:
        e = st.entry(*key)
        assert codec == int(e["codec"])
        stored = raw[int(e["offset"]):int(e["offset"]) + int(e["stored_bytes"])] \
            if not (int(e["flags"]) & 1) else b""
        assert data == stored
        n_payload += bool(data)
        np.testing.assert_array_equal(brickstore.decode(vol, key, codec, data), st.brick(*key))
    assert n_payload > 0
    if vid == "ct_z":
        assert any(c_ == 2 for _, c_, _ in got)  # compressed bytes really passed through
        # A fetched frame whose header declares 1 TiB is refused, not decoded into 1 TiB.
        zstandard = pytest.importorskip("zstandard")
        key = next(k for k, c_, d in got if c_ == 2)
        bomb = zstd_frame_declaring(zstandard.ZstdCompressor().compress(b"\0" * 1000), 1 << 40)
        with pytest.raises(ValueError, match="zstd frame declares"):
            brickstore.decode(vol, key, 2, bomb)
    # The payload's crc32c is the entry's, and ordinals count the request.
    pays = list(c.fetch_payloads(vid, keys[:5]))
    assert [p.ordinal for p in pays] == list(range(5))
    for p in pays:
        e = st.entry(p.key.level, p.key.x, p.key.y, p.key.z)
        assert p.crc32c == int(e["crc32c"]) and p.flags == int(e["flags"])


@pytest.mark.parametrize("variant", ["max", "min"])
def test_fetch_extremes_bytes_as_stored(served, stores, variant):
    _, c = served
    path = stores / "ct_z.gvx"
    st = Store(str(path))
    vol = c.get_volume("ct_z")
    keys = [k for k in all_keys(st) if k[0] >= 1] + [(0, 1, 1, 1)]  # level 0: the mean's brick
    raw = path.read_bytes()
    got = list(c.fetch_bricks("ct_z", keys, variant=variant))
    assert [g[0] for g in got] == keys
    differs = 0
    for key, codec, data in got:
        e = st.entry(*key, variant=variant)
        assert codec == int(e["codec"])
        off = int(e["offset"])
        stored = b"" if int(e["flags"]) & 1 else raw[off:off + int(e["stored_bytes"])]
        assert data == stored
        b = brickstore.decode(vol, key, codec, data, variant)
        np.testing.assert_array_equal(b, st.brick(*key, variant=variant))
        differs += not np.array_equal(b, st.brick(*key))
    assert differs > 0  # a real other pyramid, not the mean again
    pays = list(c.fetch_payloads("ct_z", keys[:3], variant=variant))
    assert all(p.variant == ("mean", "max", "min").index(variant) for p in pays)


def test_mean_only_store_refuses_other_variants(tmp_path, server_factory):
    root, src = tmp_path / "root", tmp_path / "src"
    root.mkdir()
    src.mkdir()
    shutil.copy(phantom_store(src, "v1", (40, 40, 40), "none", 16, extra=["--no-extremes"]), root / "v1.gvx")
    s = server_factory(root)
    c = brickstore.connect(s.addr, timeout=10)
    [summary] = c.list_volumes()
    assert summary.variants == 1
    v = c.get_volume("v1")
    assert v.variants == 1 and len(v.entries) == v.brick_count
    assert len(list(c.fetch_bricks("v1", [(1, 0, 0, 0)]))) == 1
    with pytest.raises(grpc.RpcError) as e:
        list(c.fetch_bricks("v1", [(1, 0, 0, 0)], variant="max"))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "no max variant" in e.value.details()
    c.close()


def test_health(served):
    _, c = served
    assert c.health() == "SERVING"
    assert c.health("gvx.brickstore.v1.BrickStore") == "SERVING"


def test_invalid_keys(served):
    _, c = served
    v = c.get_volume("ct_z")
    bad = [(v.num_levels, 0, 0, 0), (0, v.levels[0].bricks[0], 0, 0), (0, 0, 0, 1 << 30)]
    for k in bad:
        with pytest.raises(grpc.RpcError) as e:
            list(c.fetch_bricks("ct_z", [(0, 0, 0, 0), k]))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT


def test_too_many_keys(served):
    _, c = served
    keys = [(0, 0, 0, 0)] * 65  # the fixture's --max-keys is 64
    with pytest.raises(grpc.RpcError) as e:
        list(c.fetch_bricks("ct_z", keys))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "too many keys" in e.value.details()
    assert len(list(c.fetch_bricks("ct_z", keys[:64]))) == 64


@pytest.mark.parametrize("vid", ["nope", "../outside", "a/b", "", ".", "..", ".ct_z",
                                 "../root/ct_z", "ct_z.gvx/..", "/etc/passwd", "x" * 129])
def test_unknown_and_traversal_ids(served, vid):
    _, c = served
    for call in (lambda: c.get_volume(vid), lambda: list(c.fetch_bricks(vid, [(0, 0, 0, 0)]))):
        with pytest.raises(grpc.RpcError) as e:
            call()
        assert e.value.code() in (grpc.StatusCode.NOT_FOUND, grpc.StatusCode.INVALID_ARGUMENT)
    if vid == "nope":
        assert e.value.code() == grpc.StatusCode.NOT_FOUND


def test_hot_add_and_temp_files(stores, tmp_path, server_factory):
    root = tmp_path / "root"
    root.mkdir()
    shutil.copy(stores / "ct_n.gvx", root / "ct_n.gvx")
    s = server_factory(root)
    c = brickstore.connect(s.addr, timeout=10)
    assert [v.volume_id for v in c.list_volumes()] == ["ct_n"]
    data = (stores / "ct_z.gvx").read_bytes()
    # A half-written temporary of the atomic writer, and a truncated non-dot file.
    (root / ".x.gvx.tmp-1").write_bytes(data[: len(data) // 2])
    (root / "trunc.gvx").write_bytes(data[: len(data) // 2])
    (root / "notes.txt").write_text("not a store")
    assert [v.volume_id for v in c.list_volumes()] == ["ct_n"]
    for vid in ("trunc", ".x", ".x.gvx.tmp-1"):
        with pytest.raises(grpc.RpcError):
            c.get_volume(vid)
    # Copied in atomically (temporary name, then rename): appears without restart, first via
    # a lookup miss, then in the list.
    tmp = root / ".fresh.gvx.tmp-99"
    tmp.write_bytes(data)
    os.rename(tmp, root / "fresh.gvx")
    time.sleep(0.25)  # the miss-rescan rate limit is 200 ms
    assert c.get_volume("fresh").brick_count == Store(str(stores / "ct_z.gvx")).bricks_per_variant
    assert [v.volume_id for v in c.list_volumes()] == ["ct_n", "fresh"]
    assert len(list(c.fetch_bricks("fresh", [(0, 1, 1, 1)]))) == 1
    # A removed store disappears.
    os.remove(root / "ct_n.gvx")
    assert [v.volume_id for v in c.list_volumes()] == ["fresh"]
    c.close()


@pytest.mark.parametrize("args", [
    ["--listen", "0.0.0.0:0"],
    ["--listen", "[::]:0"],
    ["--require-auth"],
    ["--require-auth", "--token-file", "TOKEN"],
])
def test_refuses_insecure_exposure(stores, tmp_path, server_factory, args):
    tok = tmp_path / "token"
    tok.write_text(TOKEN + "\n")
    args = [str(tok) if a == "TOKEN" else a for a in args]
    s = server_factory(stores, *args, expect_start=False)
    assert s.wait(timeout=10) == 2
    err = s.stderr()
    assert "refusing" in err and "TLS" in err
    assert TOKEN not in err


def test_tls_and_token(stores, tmp_path, server_factory):
    cert, key = self_signed(tmp_path)
    tok = tmp_path / "token"
    tok.write_text(TOKEN + "\n")
    s = server_factory(stores, "--require-auth", "--tls-cert", cert, "--tls-key", key,
                       "--token-file", tok, "--log-requests")
    assert "TLS" in s.stderr() and "bearer token required" in s.stderr()
    for token in (None, "wrong-token-0123456789", TOKEN[:-1], TOKEN + "x", "Bearer " + TOKEN):
        c = brickstore.connect(s.addr, token=token, tls_ca=str(cert), timeout=10)
        for call in (c.list_volumes, lambda: c.get_volume("ct_z"),
                     lambda: list(c.fetch_bricks("ct_z", [(0, 0, 0, 0)]))):
            with pytest.raises(grpc.RpcError) as e:
                call()
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        c.close()
    c = brickstore.connect(s.addr, token=TOKEN, tls_ca=str(cert), timeout=10)
    assert [v.volume_id for v in c.list_volumes()] == ["ct_n", "ct_z"]
    assert len(list(c.fetch_bricks("ct_z", [(0, 0, 0, 0), (1, 1, 1, 1)]))) == 2
    assert c.health() == "SERVING"  # health needs no token (for probes); it reveals nothing
    c.close()
    # A plaintext client cannot talk to the TLS port.
    p = brickstore.connect(s.addr, token=TOKEN, timeout=3)
    with pytest.raises(grpc.RpcError) as e:
        p.list_volumes()
    assert e.value.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
    p.close()
    s.stop()
    log = s.stderr()
    assert "FetchBricks ct_z" in log  # the request log is there, and carries no secret
    assert TOKEN not in log and TOKEN[:12] not in log


def test_corrupt_payload_is_a_per_key_error(stores, tmp_path, server_factory):
    root = tmp_path / "root"
    root.mkdir()
    path = root / "bad.gvx"
    shutil.copy(stores / "ct_n.gvx", path)
    st = Store(str(path))
    keys = [k for k in all_keys(st) if not (int(st.entry(*k)["flags"]) & 1)][:3]
    e = st.entry(*keys[1])
    data = bytearray(path.read_bytes())
    data[int(e["offset"]) + 5] ^= 0xFF  # payload only: header and index CRCs still hold
    path.write_bytes(bytes(data))
    s = server_factory(root)
    c = brickstore.connect(s.addr, timeout=10)
    pays = list(c.fetch_payloads("bad", keys))
    assert [p.ordinal for p in pays] == [0, 1, 2]
    assert pays[0].error_code == 0 and pays[2].error_code == 0 and pays[0].data
    assert pays[1].error_code == grpc.StatusCode.DATA_LOSS.value[0] and not pays[1].data
    with pytest.raises(brickstore.BrickFetchError) as err:
        list(c.fetch_bricks("bad", keys))
    assert err.value.key == keys[1] and err.value.code == grpc.StatusCode.DATA_LOSS
    c.close()



def test_unread_index_streams_take_stream_slots(tmp_path, server_factory):
    """GetBrickIndex streams whose clients do not read count against --max-streams with
    FetchBricks: more of them than the server's thread quota (2 x max-streams + 16) get
    RESOURCE_EXHAUSTED at once instead of holding every thread, and other calls go on."""
    root, src = tmp_path / "root", tmp_path / "src"
    root.mkdir()
    src.mkdir()
    # 4-voxel bricks: an index of 190 KB, which a client that does not read cannot take in
    # (BDP probing off keeps its window at 64 KB), so the server's Write blocks.
    shutil.copy(phantom_store(src, "idx", (48, 48, 48), "lz4", 4), root / "idx.gvx")
    n = 2
    s = server_factory(root, "--max-streams", n)
    opts = [("grpc.http2.bdp_probe", 0), ("grpc.max_receive_message_length", 64 << 20)]
    chans = [grpc.insecure_channel(s.addr, options=opts) for _ in range(2 * n + 16 + 2)]
    req = brickstore.pb.GetBrickIndexRequest(volume_id="idx", all_variants=True)
    calls = [brickstore.pb_grpc.BrickStoreStub(ch).GetBrickIndex(req, timeout=30) for ch in chans]
    c = brickstore.connect(s.addr, timeout=5)
    try:
        deadline = time.monotonic() + 10
        while sum(x.done() for x in calls) < len(calls) - n and time.monotonic() < deadline:
            time.sleep(0.02)
        refused = [x for x in calls if x.done()]
        assert len(refused) == len(calls) - n  # n streams are held, every other one refused
        for x in refused:
            assert x.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            # The service's own refusal, or gRPC's where the calls came faster than the
            # refusing handlers gave their threads back (seen in one fresh-clone CI run on the
            # 2-core VM):
            # either way refused at once, without a thread held.
            assert ("too many concurrent" in x.details()
                    or x.details() == "Server Threadpool Exhausted"), x.details()
        time.sleep(0.2)
        assert sum(x.done() for x in calls) == len(calls) - n  # the held ones are still held
        # Unary calls are answered meanwhile; a FetchBricks stream waits for a slot like them.
        assert [v.volume_id for v in c.list_volumes()] == ["idx"]
        assert c.get_volume_message("idx", omit_index=True).brick_count > 0
        with pytest.raises(grpc.RpcError) as e:
            list(c.fetch_bricks("idx", [(0, 0, 0, 0)]))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    finally:
        for x in calls:
            x.cancel()
        for ch in chans:
            ch.close()
    # Cancelled streams give their slots back.
    st = Store(str(root / "idx.gvx"))
    deadline = time.monotonic() + 10
    while True:
        try:
            chunks = list(c.stub.GetBrickIndex(req, timeout=10))
            break
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.RESOURCE_EXHAUSTED or time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    assert b"".join(ch.index_entries for ch in chunks) == st.entries.tobytes()
    assert len(list(c.fetch_bricks("idx", [(0, 0, 0, 0)]))) == 1
    c.close()


# A client that opens a FetchBricks stream, reads one payload and stops its own process: to the
# server it is a client whose host vanished (its TCP still acknowledges, nothing answers pings).
_VANISHING_CLIENT = """
import os, signal, sys
import grpc
from gvx_client import brickstore
ch = grpc.insecure_channel(sys.argv[1], options=[("grpc.http2.bdp_probe", 0)])
keys = [brickstore.pb.BrickKey(level=0, x=x, y=y, z=z)
        for z in range(4) for y in range(4) for x in range(4)] * 8
stream = brickstore.pb_grpc.BrickStoreStub(ch).FetchBricks(
    brickstore.pb.FetchBricksRequest(volume_id="ct_z", keys=keys))
next(stream)
print("reading", flush=True)
os.kill(os.getpid(), signal.SIGSTOP)
"""


def test_vanished_client_gives_its_stream_slot_back(stores, server_factory):
    """A client whose host vanishes mid-stream (here: a stopped process, which answers no
    keepalive ping) held its --max-streams slot for ever: its stream's Write waited on a full
    flow-control window, and after --max-streams such clients every FetchBricks was
    RESOURCE_EXHAUSTED until a restart. The server now pings (--keepalive-time-ms) and drops a
    connection whose ping goes unanswered (--keepalive-timeout-ms), freeing the slot."""
    import subprocess
    import sys

    s = server_factory(stores, "--max-streams", 1, "--keepalive-time-ms", 1000,
                       "--keepalive-timeout-ms", 500)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(Path(__file__).resolve().parents[1] / "client"), os.environ.get("PYTHONPATH", "")]))
    child = subprocess.Popen([sys.executable, "-c", _VANISHING_CLIENT, s.addr],
                             stdout=subprocess.PIPE, env=env)
    c = brickstore.connect(s.addr, timeout=5)
    try:
        assert child.stdout.readline() == b"reading\n"
        # The slot is taken while the client is stopped ...
        with pytest.raises(grpc.RpcError) as e:
            list(c.fetch_bricks("ct_z", [(0, 0, 0, 0)]))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        # ... and given back once a ping goes unanswered (1 s + 0.5 s, with room).
        deadline = time.monotonic() + 15
        while True:
            try:
                assert len(list(c.fetch_bricks("ct_z", [(0, 0, 0, 0)]))) == 1
                break
            except grpc.RpcError as e:
                if e.code() != grpc.StatusCode.RESOURCE_EXHAUSTED or time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
    finally:
        c.close()
        child.kill()  # SIGKILL ends a stopped process too
        child.wait(timeout=10)
    assert s.alive()


def test_max_keys_fits_the_receive_limit(stores, server_factory):
    """--max-keys is at most 131072: a request of that many keys in their largest encoding
    (every field a 5-byte varint: 26 bytes a key) still fits the server's 4 MiB receive limit,
    so it reaches the server's own checks instead of failing as too large to receive."""
    cap = 131072
    s = server_factory(stores, "--max-keys", cap + 1, expect_start=False)
    assert s.wait(timeout=10) == 2
    assert "--max-keys wants an integer in [1, 131072]" in s.stderr()
    s = server_factory(stores, "--max-keys", cap)
    c = brickstore.connect(s.addr, timeout=20)
    assert c.get_volume_message("ct_z", omit_index=True).max_keys == cap
    big = 0xFFFFFFFF
    worst = brickstore.pb.BrickKey(level=big, x=big, y=big, z=big)
    req = brickstore.pb.FetchBricksRequest(volume_id="ct_z", keys=[worst] * cap, variant=2)
    assert req.ByteSize() > cap * 26 > 3 << 20
    with pytest.raises(grpc.RpcError) as e:
        list(c.stub.FetchBricks(req, timeout=20))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "key 0 (level 4294967295" in e.value.details()  # received and parsed whole
    req.keys.append(worst)
    with pytest.raises(grpc.RpcError) as e:
        list(c.stub.FetchBricks(req, timeout=20))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "too many keys: 131073 > limit 131072" in e.value.details()
    # Every key of a request at the cap is read and checked: only the last is outside.
    req = brickstore.pb.FetchBricksRequest(
        volume_id="ct_z", keys=[brickstore.pb.BrickKey()] * (cap - 1) + [worst])
    with pytest.raises(grpc.RpcError) as e:
        list(c.stub.FetchBricks(req, timeout=20))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert f"key {cap - 1} (level" in e.value.details()
    assert len(list(c.fetch_bricks("ct_z", [(0, 0, 0, 0)] * 4096))) == 4096
    c.close()


def test_store_with_bricks_over_the_send_limit_is_not_served(tmp_path, server_factory):
    """A store whose largest stored brick cannot be sent under --max-message-mb is skipped
    with one log line naming it and the flag to raise (rather than failing every fetch of it
    as a whole); with the limit raised as told it is served and its brick fetched."""
    root, src = tmp_path / "root", tmp_path / "src"
    root.mkdir()
    src.mkdir()
    # One brick of 130^3 uint16 (4,394,000 bytes uncompressed), over a 4 MiB limit.
    big = phantom_store(src, "big", (128, 128, 128), "none", 128, extra=["--no-extremes"])
    shutil.copy(big, root / "big.gvx")
    shutil.copy(phantom_store(src, "small", (32, 32, 32), "none", 16), root / "small.gvx")
    e = Store(str(root / "big.gvx")).entry(0, 0, 0, 0)
    assert int(e["stored_bytes"]) == 130 ** 3 * 2 > 4 << 20
    s = server_factory(root, "--max-message-mb", 4, "--log-requests")
    assert ("skipping big: a brick of 4394000 bytes as stored does not fit the 4 MiB message "
            "limit; raise --max-message-mb to 5 or more") in s.stderr()
    c = brickstore.connect(s.addr, timeout=10)
    assert [v.volume_id for v in c.list_volumes()] == ["small"]
    with pytest.raises(grpc.RpcError) as err:
        c.get_volume("big")
    assert err.value.code() == grpc.StatusCode.NOT_FOUND
    assert len(list(c.fetch_bricks("small", [(0, 0, 0, 0), (1, 0, 0, 0)]))) == 2
    c.close()
    s = server_factory(root, "--max-message-mb", 5, "--log-requests")
    c = brickstore.connect(s.addr, timeout=10)
    assert [v.volume_id for v in c.list_volumes()] == ["big", "small"]
    [(key, codec, data)] = list(c.fetch_bricks("big", [(0, 0, 0, 0)]))
    off = int(e["offset"])
    assert data == (root / "big.gvx").read_bytes()[off:off + int(e["stored_bytes"])]
    c.close()
    s.stop()
    assert "FetchBricks big (mean): 1 keys, 4394000 bytes, 0 errors" in s.stderr()
    assert "went away" not in s.stderr()


def test_read_ahead_is_bounded_in_bytes(tmp_path, server_factory):
    """A FetchBricks stream reads ahead of what it has sent at most --read-ahead-mb of stored
    bytes (and always one brick): 32 bricks of the largest size (288^3 float32) would otherwise
    be 3 GB per stream. The bricks come back the same, in order, under any bound."""
    root, src = tmp_path / "root", tmp_path / "src"
    root.mkdir()
    src.mkdir()
    # 8 level-0 bricks of 66^3 uint16, uncompressed: 574,992 bytes each as stored.
    shutil.copy(phantom_store(src, "b", (128, 128, 128), "none", 64), root / "b.gvx")
    st = Store(str(root / "b.gvx"))
    keys = [(0, x, y, z) for z in range(2) for y in range(2) for x in range(2)]
    size = {k: int(st.entry(*k)["stored_bytes"]) for k in keys}
    assert all(v == 66 ** 3 * 2 for v in size.values()), size
    raw = (root / "b.gvx").read_bytes()
    peaks = {}
    for mb in (None, 1, 2):
        s = server_factory(root, "--log-requests", *(["--read-ahead-mb", mb] if mb else []))
        c = brickstore.connect(s.addr, timeout=10)
        got = list(c.fetch_bricks("b", keys))
        c.close()
        assert [g[0] for g in got] == keys
        for key, _, data in got:
            off = int(st.entry(*key)["offset"])
            assert data == raw[off:off + size[key]]
        s.stop()
        m = re.search(r"FetchBricks b \(mean\): 8 keys, \d+ bytes, 0 errors, [\d.]+ ms, "
                      r"read ahead at most (\d+) bytes", s.stderr())
        assert m, s.stderr()
        peaks[mb] = int(m.group(1))
    one = 66 ** 3 * 2
    assert peaks[None] == 8 * one, peaks   # 128 MiB: the whole request at once
    assert peaks[1] == one, peaks          # 1 MiB holds one brick
    assert peaks[2] == 3 * one, peaks      # 2 MiB holds three (1,724,976 bytes)


def recrc(data):
    """Redoes the index, metadata and header CRCs of a store's bytes (so only a change is wrong)."""
    io, ic, mo, mb = struct.unpack_from("<4Q", data, 48)
    data[240:244] = struct.pack("<I", crc32c(bytes(data[io : io + 32 * ic])))
    data[244:248] = struct.pack("<I", crc32c(bytes(data[mo : mo + mb])))
    data[508:512] = struct.pack("<I", crc32c(bytes(data[:508])))
    return bytes(data)


def test_damaged_and_crafted_stores_are_not_served(stores, tmp_path, server_factory):
    """Stores that no reader could use are skipped at load (NOT_FOUND, left out of
    ListVolumes), the server stays up and serves the good store beside them: an uncompressed
    payload shorter than a brick (its CRCs right) and metadata that is not UTF-8 were served
    (the first undecodable by every client, the second breaking GetVolume with an opaque
    INTERNAL); metadata of 1 TiB in a sparse file, a truncated store, and a store truncated in
    place while served."""
    root = tmp_path / "root"
    root.mkdir()
    good = (stores / "ct_n.gvx").read_bytes()
    (root / "good.gvx").write_bytes(good)
    st = Store(str(stores / "ct_n.gvx"))
    bx, by, bz = st.levels[0].bricks
    i = next(i for i in range(bx * by * bz) if not st.entries["flags"][i] & 1)
    e = st.entries.copy()
    e["stored_bytes"][i] -= 2
    off = int(e["offset"][i])
    e["crc32c"][i] = crc32c(good[off : off + int(e["stored_bytes"][i])])
    n0, t = bx * by * bz, st.bricks_per_variant
    for v in range(1, st.variants):
        e[v * t : v * t + n0] = e[:n0]
    data = bytearray(good)
    data[st.index_offset : st.index_offset + e.nbytes] = e.tobytes()
    (root / "short.gvx").write_bytes(recrc(data))
    data = bytearray(good[: st.meta_offset]) + b'{"modality": "CT\xff"}'
    struct.pack_into("<Q", data, 72, len(data) - st.meta_offset)
    (root / "utf.gvx").write_bytes(recrc(data))
    data = bytearray(good)
    struct.pack_into("<Q", data, 72, 1 << 40)
    (root / "bigmeta.gvx").write_bytes(recrc(data))
    os.truncate(root / "bigmeta.gvx", st.meta_offset + (1 << 40))
    (root / "truncated.gvx").write_bytes(good[: len(good) // 2])
    (root / "cut.gvx").write_bytes(good)

    s = server_factory(root)
    c = brickstore.connect(s.addr, timeout=10)
    assert [v.volume_id for v in c.list_volumes()] == ["cut", "good"]
    c.get_volume("cut")
    os.truncate(root / "cut.gvx", len(good) - 1)  # in place, while served
    for vid in ("short", "utf", "bigmeta", "truncated", "cut"):
        with pytest.raises(grpc.RpcError) as err:
            c.get_volume(vid)
        assert err.value.code() == grpc.StatusCode.NOT_FOUND, vid
    keys = all_keys(st)[:4]
    got = list(c.fetch_bricks("good", keys))
    assert [k for k, _, _ in got] == keys
    assert [v.volume_id for v in c.list_volumes()] == ["good"]
    assert s.alive()
    c.close()


@pytest.mark.parametrize("soft, hard", [(128, 128), (128, 4096)])
def test_more_stores_than_open_files(tmp_path, soft, hard):
    """Every served store holds an open file. With more stores than the open file limit (1024
    by default; here 128 and 200 stores) gRPC found no descriptor for its eventfd and the
    server aborted at start. It now raises its soft limit to the hard one (then serves all),
    and under a hard limit serves at most three quarters of it, logging how many it left out
    and which limit to raise, and answers every call."""
    import resource

    root, src = tmp_path / "root", tmp_path / "src"
    root.mkdir()
    src.mkdir()
    one = phantom_store(src, "one", (16, 16, 16), "none", 8)
    for i in range(200):
        os.link(one, root / f"s{i:03d}.gvx")

    def limit():
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))

    argv = [tool("gvx-brickstore"), "--root", root, "--listen", "127.0.0.1:0"]
    s = Proc(argv, tmp_path / "server.log", preexec_fn=limit)  # raises if it does not start
    try:
        c = brickstore.connect(s.addr, timeout=10)
        vols = c.list_volumes()
        if hard >= 4096:
            assert len(vols) == 200
            assert "open file limit 4096" in s.stderr()
        else:
            assert len(vols) == 64  # 128 less a quarter, at least 64, for gRPC and streams
            assert ("not serving 136 more stores: at most 64 are served, each holding an open "
                    "file (raise the open file limit, ulimit -n)") in s.stderr()
            assert "skipping" not in s.stderr()
        assert len(list(c.fetch_bricks(vols[-1].volume_id, [(0, 0, 0, 0)]))) == 1
        chans = [brickstore.connect(s.addr, timeout=10) for _ in range(20)]
        assert all(len(x.list_volumes()) == len(vols) for x in chans)
        for x in chans:
            x.close()
        c.close()
        assert s.alive()
    finally:
        s.stop()


def with_metadata(good, meta):
    """A store's bytes with its metadata replaced by ``meta`` (a dict; CRCs redone)."""
    import json

    io, ic, mo, mb = struct.unpack_from("<4Q", good, 48)
    raw = json.dumps(meta).encode()
    data = bytearray(good[:mo]) + raw
    struct.pack_into("<Q", data, 72, len(raw))
    return recrc(data)


def test_metadata_and_index_fit_the_send_limit(tmp_path, server_factory):
    """GetVolume and ListVolumes answers fit --max-message-mb, whatever the metadata: a store
    whose metadata alone does not fit is skipped at load (one log line naming the flag, as for
    too large bricks), where every GetVolume of it failed with gRPC's opaque "Sent message
    larger than max"; an index that does not fit beside the metadata goes by GetBrickIndex
    (the client does that by itself), where GetVolume failed; and a "modality" too long to be
    one is left out of the summary, where two stores with 3 MiB of it broke ListVolumes for
    every volume."""
    import json

    root, src = tmp_path / "root", tmp_path / "src"
    root.mkdir()
    src.mkdir()
    good = phantom_store(src, "good", (32, 32, 32), "none", 16).read_bytes()
    meta = json.loads(good[struct.unpack_from("<Q", good, 64)[0]:][
        : struct.unpack_from("<Q", good, 72)[0]])
    (root / "good.gvx").write_bytes(good)
    (root / "huge_meta.gvx").write_bytes(with_metadata(good, dict(meta, notes="n" * (5 << 20))))
    for name in ("long_modality_1", "long_modality_2"):
        (root / f"{name}.gvx").write_bytes(with_metadata(good, dict(meta, modality="M" * (3 << 20))))
    # An index of 1.5 MB (all variants) under 3 MiB of metadata: 4.5 MiB together.
    many = phantom_store(src, "many", (96, 96, 96), "lz4", 4).read_bytes()
    mmeta = json.loads(many[struct.unpack_from("<Q", many, 64)[0]:][
        : struct.unpack_from("<Q", many, 72)[0]])
    (root / "many.gvx").write_bytes(with_metadata(many, dict(mmeta, notes="n" * (3 << 20))))
    st = Store(str(root / "many.gvx"))
    assert 1 << 20 < st.entries.nbytes < 2 << 20

    s = server_factory(root, "--max-message-mb", 4)
    assert re.search(r"skipping huge_meta: its metadata of 52\d{5} bytes does not fit the 4 MiB "
                     r"message limit; raise --max-message-mb to 6 or more", s.stderr()), s.stderr()
    c = brickstore.connect(s.addr, timeout=10)
    vols = {v.volume_id: v for v in c.list_volumes()}
    assert sorted(vols) == ["good", "long_modality_1", "long_modality_2", "many"]
    assert vols["good"].modality == "CT" and vols["long_modality_1"].modality == ""
    with pytest.raises(grpc.RpcError) as err:
        c.get_volume("huge_meta")
    assert err.value.code() == grpc.StatusCode.NOT_FOUND
    assert json.loads(c.get_volume("long_modality_1").metadata_json)["modality"] == "M" * (3 << 20)
    v = c.get_volume_message("many", all_variants=True)
    assert not v.index_inline and not v.index_entries
    info = c.get_volume("many")  # by GetBrickIndex
    assert info.entries.tobytes() == st.entries.tobytes()
    assert c.get_volume_message("many").index_inline  # the mean's index alone fits
    assert c.get_volume_message("good", all_variants=True).index_inline
    c.close()


def file_header_crc(path):
    """CRC-32C of a store file's header bytes [0, 508), computed here from the file."""
    head = Path(path).read_bytes()[:512]
    assert int.from_bytes(head[508:512], "little") == crc32c(head[:508])
    return crc32c(head[:508])


def drain(stream):
    """The messages a server stream sent, and the error it ended with (None: OK)."""
    got = []
    try:
        for m in stream:
            got.append(m)
    except grpc.RpcError as e:
        return got, e
    return got, None


def stored_bytes(path, st, key):
    """A brick's payload as stored in the file (b"" for a constant brick)."""
    e = st.entry(*key)
    if int(e["flags"]) & 1:
        return b""
    off = int(e["offset"])
    return Path(path).read_bytes()[off:off + int(e["stored_bytes"])]


def test_header_crc_and_a_store_replaced_under_its_id(stores, tmp_path, server_factory):
    """Volume.header_crc32c is the CRC of the file's header; FetchBricks and GetBrickIndex with
    expect_header_crc32c serve only the store that CRC belongs to (FAILED_PRECONDITION and no
    payload otherwise, 0: no check); a store replaced by rename under the same id is served at
    the next call (no rescan: --rescan-seconds is an hour), and a stream begun on the old file
    finishes with the old file's bytes."""
    root = tmp_path / "root"
    root.mkdir()
    path = root / "v.gvx"
    shutil.copy(stores / "ct_n.gvx", path)
    s = server_factory(root, "--rescan-seconds", 3600)
    c = brickstore.connect(s.addr, timeout=10)
    old = Store(str(path))
    old_crc = file_header_crc(path)
    v = c.get_volume_message("v")
    assert v.header_crc32c == old_crc != 0
    assert c.get_volume_message("v", all_variants=True, omit_index=True).header_crc32c == old_crc
    keys = all_keys(old)[:6]
    old_bytes = [stored_bytes(path, old, k) for k in keys]
    assert any(old_bytes)
    wrong = old_crc ^ 0x5A5A5A5A
    assert wrong != 0
    for expect in (old_crc, 0):  # the right value, and none: served as always
        got = list(c.fetch_bricks("v", keys, expect_header_crc32c=expect))
        assert [d for _, _, d in got] == old_bytes
        chunks = c.stub.GetBrickIndex(brickstore.pb.GetBrickIndexRequest(
            volume_id="v", all_variants=True, expect_header_crc32c=expect), timeout=10)
        assert b"".join(ch.index_entries for ch in chunks) == old.entries.tobytes()
    # A wrong value: the call fails before sending anything, saying both CRCs.
    got, err = drain(c.fetch_payloads("v", keys, expect_header_crc32c=wrong))
    assert got == [] and err.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert f"header CRC 0x{old_crc:08x} now, 0x{wrong:08x} expected" in err.details()
    assert "was replaced" in err.details() and "open it again" in err.details()
    # ... even where the keys would be invalid for the store now (they were chosen from another).
    got, err = drain(c.fetch_payloads("v", [(0, 99, 0, 0)], expect_header_crc32c=wrong))
    assert got == [] and err.code() == grpc.StatusCode.FAILED_PRECONDITION
    got, err = drain(c.stub.GetBrickIndex(brickstore.pb.GetBrickIndexRequest(
        volume_id="v", expect_header_crc32c=wrong), timeout=10))
    assert got == [] and err.code() == grpc.StatusCode.FAILED_PRECONDITION

    # A long stream begun on the old file, read one payload at a time around the replacement.
    long_keys = [keys[i % len(keys)] for i in range(2000)]
    stream = c.fetch_payloads("v", long_keys, expect_header_crc32c=old_crc)
    first = next(stream)
    assert first.data == old_bytes[0]
    # The writer's way: a temporary name in the folder, renamed onto v.gvx.
    tmp = root / ".v.gvx.tmp-77"
    shutil.copy(stores / "ct_z.gvx", tmp)
    os.rename(tmp, path)
    new = Store(str(path))
    new_crc = file_header_crc(path)
    assert new_crc != old_crc
    v = c.get_volume_message("v")  # at once: no rescan since the rename
    assert v.header_crc32c == new_crc and v.file_bytes == path.stat().st_size
    assert v.index_entries == new.entries[: new.bricks_per_variant].tobytes()
    got, err = drain(c.fetch_payloads("v", keys, expect_header_crc32c=old_crc))
    assert got == [] and err.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert f"header CRC 0x{new_crc:08x} now, 0x{old_crc:08x} expected" in err.details()
    got = list(c.fetch_bricks("v", keys, expect_header_crc32c=new_crc))
    assert [d for _, _, d in got] == [stored_bytes(path, new, k) for k in keys]
    # gvx_client's VolumeInfo carries the identity, for its fetches.
    info = c.get_volume("v")
    assert info.header_crc32c == new_crc
    assert [d for _, _, d in c.fetch_bricks("v", keys, expect_header_crc32c=info.header_crc32c)]
    # The stream begun before the replacement finishes with the old file's bytes.
    rest, err = drain(stream)
    assert err is None and len(rest) == len(long_keys) - 1
    assert [p.data for p in rest] == [old_bytes[i % len(keys)] for i in range(1, len(long_keys))]
    assert all(p.error_code == 0 for p in rest)
    # Removed: NOT_FOUND at once.
    os.remove(path)
    with pytest.raises(grpc.RpcError) as e:
        c.get_volume_message("v")
    assert e.value.code() == grpc.StatusCode.NOT_FOUND
    c.close()


class _IndexProxy(brickstore.pb_grpc.BrickStoreServicer):
    """A brick store in front of a real one whose answers are changed as a server that is not
    GVX's, or a damaged link, could change them: ``volume(v)`` edits each Volume; ``chunked``
    sends the index by GetBrickIndex only, re-cut into chunks of 5 entries that
    ``chunks(list)`` may reorder or edit; ``payloads(list)`` edits a FetchBricks stream."""

    def __init__(self, addr, volume=None, chunked=False, chunks=None, payloads=None):
        self.channel = grpc.insecure_channel(addr)
        self.stub = brickstore.pb_grpc.BrickStoreStub(self.channel)
        self.volume, self.chunked, self.chunks = volume, chunked, chunks
        self.payloads = payloads

    def GetVolume(self, request, context):
        v = self.stub.GetVolume(request, timeout=10)
        if self.chunked:
            v.index_inline = False
            v.index_entries = b""
        if self.volume:
            self.volume(v)
        return v

    def GetBrickIndex(self, request, context):
        raw = b"".join(c.index_entries for c in self.stub.GetBrickIndex(request, timeout=10))
        step = 5 * 32
        out = [brickstore.pb.BrickIndexChunk(first=i // 32, index_entries=raw[i:i + step])
               for i in range(0, len(raw), step)]
        yield from (self.chunks(out) if self.chunks else out)

    def FetchBricks(self, request, context):
        out = list(self.stub.FetchBricks(request, timeout=10))
        yield from (self.payloads(out) if self.payloads else out)


@pytest.fixture
def index_proxy(served):
    """Starts an _IndexProxy (its keyword arguments) in front of the served store; returns a
    brick store client connected to it."""
    from concurrent import futures

    started = []

    def make(**kw):
        proxy = _IndexProxy(served[0].addr, **kw)
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
        brickstore.pb_grpc.add_BrickStoreServicer_to_server(proxy, server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        client = brickstore.connect(f"127.0.0.1:{port}", timeout=10)
        started.append((server, proxy, client))
        return client

    yield make
    for server, proxy, client in started:
        client.close()
        server.stop(0)
        proxy.channel.close()


def _flip_entry_byte(v):
    b = bytearray(v.index_entries)
    b[3 * 32 + 20] ^= 0x40  # entry 3's max: still a plausible entry
    v.index_entries = bytes(b)


def _swap(i, j, renumber=False):
    def change(chunks):
        chunks[i], chunks[j] = chunks[j], chunks[i]
        if renumber:  # firsts that agree with the new order: only the CRC can tell
            n = 0
            for c in chunks:
                c.first, n = n, n + len(c.index_entries) // 32
        return chunks
    return change


def _half_entry(chunks):
    chunks[0].index_entries, chunks[1].index_entries = (
        chunks[0].index_entries + chunks[1].index_entries[:16], chunks[1].index_entries[16:])
    return chunks


def _repeat(chunks):
    return chunks[:2] + [chunks[1]] + chunks[3:]


def _one_chunk_too_many(chunks):
    """The index, then one chunk more whose first follows on: longer than the geometry allows."""
    last = chunks[-1]
    return chunks + [brickstore.pb.BrickIndexChunk(
        first=last.first + len(last.index_entries) // 32, index_entries=last.index_entries)]


@pytest.mark.parametrize("kw, error", [
    (dict(volume=_flip_entry_byte), r"ct_z: brick index fails its CRC-32C \(0x[0-9a-f]{8} "
                                     r"received, 0x[0-9a-f]{8} announced\)"),
    (dict(chunked=True, chunks=_swap(0, 1)),
     r"ct_z: brick index chunks out of order \(a chunk starts at entry 5, 0 entries received\)"),
    (dict(chunked=True, chunks=_swap(1, 2, renumber=True)), r"ct_z: brick index fails its CRC"),
    (dict(chunked=True, chunks=_repeat), r"ct_z: brick index chunks out of order \(a chunk "
                                         r"starts at entry 5, 10 entries received\)"),
    (dict(chunked=True, chunks=lambda c: c[:1] + c[2:]), r"ct_z: brick index chunks out of order"),
    (dict(chunked=True, chunks=lambda c: c[:-1]), r"ct_z: index has \d+ bytes, expected"),
    (dict(chunked=True, chunks=_half_entry), r"ct_z: a brick index chunk of 176 bytes is not "
                                             r"whole 32-byte entries"),
    (dict(chunked=True, chunks=_one_chunk_too_many),
     r"ct_z: the brick index stream sent more than the \d+ bytes of the volume's index \(\d+ "
     r"bytes received\); stream cancelled"),
    (dict(chunked=True), None),
    (dict(), None),
])
def test_client_checks_the_index_crc_and_chunk_order(index_proxy, stores, kw, error):
    """get_volume checks Volume.index_crc32c and BrickIndexChunk.first: an index with a byte
    changed, or whose chunks come reordered, repeated, dropped or cut mid-entry, is a
    BrickIndexError naming the volume. The client used to return such an index as it came, so
    decode() then took other bricks' entries without a word. A stream longer than the geometry
    allows is refused at the chunk that passes it (it used to be kept whole, however long, and
    refused only then). Unchanged, either path (inline or GetBrickIndex) gives the file's
    index."""
    c = index_proxy(**kw)
    if error:
        with pytest.raises(brickstore.BrickIndexError, match=error):
            c.get_volume("ct_z")
        return
    st = Store(str(stores / "ct_z.gvx"))
    assert c.get_volume("ct_z").entries.tobytes() == st.entries.tobytes()
    assert c.get_volume("ct_z", all_variants=False).entries.tobytes() == \
           st.entries[:st.bricks_per_variant].tobytes()


def test_volume_info_refuses_keys_outside_the_pyramid(served, stores):
    """VolumeInfo.index, and so decode(), with a key outside the pyramid is a KeyError naming
    the volume: (0, 4, 0, 0) of a 4-brick-wide level used to be brick (0, 0, 1, 0)'s entry, so
    decode() went by another brick's flags and constant value."""
    _, c = served
    vol = c.get_volume("ct_z")
    assert vol.levels[0].bricks == (4, 4, 4)
    for key in [(0, 4, 0, 0), (0, 0, 4, 0), (0, 0, 0, -1), (-1, 0, 0, 0),
                (vol.num_levels, 0, 0, 0)]:
        with pytest.raises(KeyError, match="ct_z: no "):
            vol.index(*key)
        with pytest.raises(KeyError, match="ct_z: no "):
            brickstore.decode(vol, key, 0, b"", variant="max")
    assert vol.index(vol.num_levels - 1, 0, 0, 0, "min") == 3 * vol.brick_count - 1


def test_decoded_bricks_are_read_only_stored_or_constant(served):
    """brickstore.decode returns a read-only array for a constant brick as for a stored one (a
    view of the payload's bytes), as Store.brick does: a constant brick was a writable np.full."""
    _, c = served
    vol = c.get_volume("ct_z")
    (key, codec, data), = c.fetch_bricks("ct_z", [(0, 1, 1, 1)])
    assert data  # a stored brick
    e = vol.entries.copy()
    e[0]["flags"], e[0]["codec"], e[0]["value"] = 1, 0, 7.0  # brick (0, 0, 0, 0) made constant
    e[0]["offset"] = e[0]["stored_bytes"] = e[0]["crc32c"] = 0
    vol.entries = e
    stored, constant = (brickstore.decode(vol, key, codec, data),
                        brickstore.decode(vol, (0, 0, 0, 0), 0, b""))
    for b in (stored, constant):
        assert not b.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            b[0, 0, 0] = 1
    assert constant[0, 0, 0] == 7


def _set(**fields):
    def change(v):
        for name, value in fields.items():
            if name == "level1_first":
                v.levels[1].first = value
            elif name == "level0_bricks":
                v.levels[0].bricks[0] = value
            else:
                setattr(v, name, value)
    return change


@pytest.mark.parametrize("change, error", [
    (_set(level1_first=63), r"ct_z: volume levels or brick count do not match its dims "
                            r"\(64, 64, 64\) and brick size 16"),
    (_set(level0_bricks=5), r"ct_z: volume levels or brick count do not match"),
    (_set(dtype=9), r"ct_z: malformed Volume message \(dtype 9, 3 dims, 16 matrix numbers\)"),
    (_set(decoded_brick_bytes=1000), r"ct_z: decoded brick size 1000 does not match"),
    (_set(variants=2), r"ct_z: volume has 2 variants \(1 or 3\)"),
    (_set(variants=2**32 - 1), r"ct_z: volume has 4294967295 variants"),
])
def test_client_checks_the_volume_geometry(index_proxy, change, error):
    """get_volume checks a Volume's levels, brick count, dtype and decoded brick size against
    its dims and brick size, as the render node does. A level's `first` one less than the
    geometry's (with a good index) used to be taken as sent, so that VolumeInfo.index picked
    the neighbouring brick's entry; dtype 9 was a bare KeyError. A variant count other than 1
    or 3 is refused before the index is read: the index's size, which bounds what a
    GetBrickIndex stream may send, follows from it."""
    c = index_proxy(volume=change)
    with pytest.raises(RuntimeError, match=error):
        c.get_volume("ct_z")


def _mean_echo(payloads):
    for p in payloads:
        p.variant = 0  # what a server that ignores FetchBricksRequest.variant sends
    return payloads


@pytest.mark.parametrize("payloads, variant, error", [
    (lambda ps: ps[:-1], "mean", r"ct_z: FetchBricks ended after 3 of 4 payloads"),
    (lambda ps: [ps[1], ps[0]] + ps[2:], "mean",
     r"ct_z: FetchBricks payload 0 is the mean brick \(1, 1, 0, 0\) \(ordinal 1\); the mean "
     r"brick \(1, 0, 0, 0\) was asked for"),
    (lambda ps: ps + ps[:1], "mean", r"ct_z: FetchBricks payload 4 is .*; no more was asked"),
    (_mean_echo, "max", r"ct_z: FetchBricks payload 0 is the mean brick \(1, 0, 0, 0\) "
                        r"\(ordinal 0\); the max brick \(1, 0, 0, 0\) was asked for"),
    (None, "max", None),
    (None, "mean", None),
])
def test_fetch_bricks_checks_the_stream(index_proxy, stores, payloads, variant, error):
    """fetch_bricks holds a stream to one payload per key in the order asked: a stream that
    ends early with an OK status, a payload out of order or past the last key, or one of
    another variant is a BrickStreamError naming the volume. It used to yield what came: three
    bricks for four keys without a word, the bricks in the wrong places, or a server's mean
    bricks for the max pyramid asked for."""
    c = index_proxy(payloads=payloads)
    keys = [(1, 0, 0, 0), (1, 1, 0, 0), (1, 0, 1, 0), (2, 0, 0, 0)]
    if error:
        with pytest.raises(brickstore.BrickStreamError, match=error):
            list(c.fetch_bricks("ct_z", keys, variant=variant))
        return
    st = Store(str(stores / "ct_z.gvx"))
    vol = c.get_volume("ct_z")
    got = list(c.fetch_bricks("ct_z", iter(keys), variant=variant))
    assert [k for k, _, _ in got] == keys
    for key, codec, data in got:
        np.testing.assert_array_equal(brickstore.decode(vol, key, codec, data, variant),
                                      st.brick(*key, variant=variant))


_UNUSABLE_FILES = (
    [(which, bad) for which in ("cert", "key", "client-ca", "brickstore-ca")
     for bad in ("missing", "folder", "empty", "not PEM")] +
    [(which, bad) for which in ("token", "render token", "brickstore-token")
     for bad in ("missing", "folder", "empty", "short", "not ASCII")])


@pytest.mark.parametrize("which, bad", _UNUSABLE_FILES)
def test_an_unusable_key_certificate_or_token_file_is_named(tmp_path, which, bad):
    """A TLS certificate, key, client CA, token (gvx-brickstore's or gvx-render's --token-file,
    gvx-render's --brickstore-token-file) or (render node) brick store CA that is missing, a
    folder, empty or not PEM (in a container: a secrets file the service's user cannot read, or
    a folder the runtime made for a name that was not there), or a token that is too short or
    not printable ASCII, exits 2 before listening, with a line naming the flag, the file and
    what is wrong. It used to be "cannot read the TLS key or certificate file" (which, and
    why?), "token file F is empty" for a folder, and for an empty or non-PEM file "cannot listen
    on 0.0.0.0:0" (exit 1) after gRPC's own errors; a bad --brickstore-ca started a node that
    could never connect. A token file's line said "token file F" or "token in F", whichever
    flag gave F (gvx-render takes two)."""
    cert, key = self_signed(tmp_path)
    token = tmp_path / "token"
    token.write_text("0123456789abcdef0123\n")
    f = tmp_path / "bad"
    if bad == "folder":
        f.mkdir()
    elif bad == "empty":
        f.write_bytes(b"")
    elif bad == "not PEM":
        f.write_bytes(b"\x30\x82\x01\x0a" + os.urandom(64))  # as a DER file starts
    elif bad == "short":
        f.write_text("zq9xzq9x\n")
    elif bad == "not ASCII":
        f.write_bytes("zq9xzq9x\u00e9zq9xzq9x\n".encode())
    paths = {"cert": cert, "key": key, "token": token, "client-ca": cert, "brickstore-ca": cert,
             "brickstore-token": token}
    paths["token" if which == "render token" else which] = f
    root = tmp_path / "root"
    root.mkdir()
    server = [tool("gvx-brickstore"), "--root", root]
    flag = {"cert": "--tls-cert", "key": "--tls-key", "token": "--token-file",
            "render token": "--token-file", "client-ca": "--tls-client-ca",
            "brickstore-ca": "--brickstore-ca",
            "brickstore-token": "--brickstore-token-file"}[which]
    if which in ("brickstore-ca", "render token", "brickstore-token"):
        server = [tool("gvx-render"), "--brickstore", "127.0.0.1:1", "--device", "cpu",
                  "--brickstore-ca", paths["brickstore-ca"], "--brickstore-token-file",
                  paths["brickstore-token"]]
    args = [*server, "--listen", "0.0.0.0:0", "--tls-cert", paths["cert"], "--tls-key",
            paths["key"], "--token-file", paths["token"]]
    if which == "client-ca":
        args += ["--tls-client-ca", paths[which]]
    r = run(args, check=False, timeout=60)
    why = {"missing": "No such file or directory", "folder": "is not a regular file (a folder)",
           "empty": "is empty", "not PEM": "is not PEM",
           "short": "is shorter than 16 characters", "not ASCII": "is not printable ASCII"}[bad]
    assert r.returncode == 2, (r.returncode, r.stderr)
    line = r.stderr.strip().splitlines()[-1]
    assert f"{flag} {f}" in line and why in line, r.stderr
    assert "listening" not in r.stderr and "0123456789abcdef0123" not in r.stderr
    assert "zq9x" not in r.stderr, r.stderr


@pytest.mark.parametrize("server", ["gvx-brickstore", "gvx-render", "gvx-render client"])
@pytest.mark.parametrize("case", ["another key", "swapped"])
def test_a_certificate_and_key_that_do_not_match_are_named(tmp_path, server, case):
    """A --tls-cert and --tls-key that are each valid PEM but not a pair (the key of another
    certificate, or the two files swapped) exit 2 before listening, with a line naming both
    files: gRPC refused the pair only when the server was built, logging "Invalid private key"
    without a file name, and the server then said "cannot listen on 0.0.0.0:0" (exit 1). The
    render node's client certificate for the brick store (--brickstore-client-cert and -key)
    is checked alike; a pair that did not match started a node that failed every handshake."""
    cert, key = self_signed(tmp_path)
    other = tmp_path / "other.key"
    other.write_bytes(self_signed_pem()[1])  # a valid key, of another certificate
    bad_cert, bad_key = (cert, other) if case == "another key" else (key, cert)
    token = tmp_path / "token"
    token.write_text("0123456789abcdef0123\n")
    root = tmp_path / "root"
    root.mkdir()
    tls = ["--listen", "0.0.0.0:0", "--token-file", token]
    if server == "gvx-brickstore":
        args = [tool("gvx-brickstore"), "--root", root, *tls, "--tls-cert", bad_cert,
                "--tls-key", bad_key]
        flags = ("--tls-cert", "--tls-key")
    else:
        args = [tool("gvx-render"), "--brickstore", "127.0.0.1:1", "--device", "cpu", *tls]
        if server == "gvx-render":
            args += ["--tls-cert", bad_cert, "--tls-key", bad_key]
            flags = ("--tls-cert", "--tls-key")
        else:
            args += ["--tls-cert", cert, "--tls-key", key, "--brickstore-ca", cert,
                     "--brickstore-client-cert", bad_cert, "--brickstore-client-key", bad_key]
            flags = ("--brickstore-client-cert", "--brickstore-client-key")
    r = run(args, check=False, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr)
    line = r.stderr.strip().splitlines()[-1]
    if case == "another key":
        assert f"{flags[1]} {bad_key} does not match {flags[0]} {bad_cert}" in line, r.stderr
    else:  # the key file given as the certificate is named first
        assert f"{flags[0]} {bad_cert} holds no PEM certificate" in line, r.stderr
    assert "listening" not in r.stderr and "cannot listen" not in r.stderr


def test_a_skipped_store_is_logged_with_the_reason(tmp_path, server_factory):
    """A file under the root that the server does not serve is logged with the reader's reason
    (naming the file), so that an operator can tell a damaged store from one the server's user
    may not read (a container's user is not the files' owner): it was "skipping ID: not a
    valid store" whatever the cause."""
    root, src = tmp_path / "root", tmp_path / "src"
    root.mkdir()
    src.mkdir()
    good = phantom_store(src, "good", (32, 32, 32), "none", 16).read_bytes()
    (root / "good.gvx").write_bytes(good)
    (root / "cut.gvx").write_bytes(good[:5000])
    (root / "text.gvx").write_text("not a store\n" * 100)
    s = server_factory(root)
    c = brickstore.connect(s.addr, timeout=10)
    assert [v.volume_id for v in c.list_volumes()] == ["good"]
    c.close()
    log = s.stderr()
    assert (f"skipping cut: {root}/cut.gvx: truncated store (index or metadata past end of "
            "file)") in log, log
    assert f"skipping text: {root}/text.gvx: not a GVX store (bad magic)" in log, log


def test_gvx_names_left_out_are_counted_in_the_log(tmp_path, server_factory):
    """A *.gvx whose name is not a volume id ("my scan.gvx") or that is a symbolic link was left
    out of ListVolumes without a word; the log now counts them, once until the counts change,
    without the names (a name that is no id may be a patient's)."""
    root, src = tmp_path / "root", tmp_path / "src"
    root.mkdir()
    src.mkdir()
    good = phantom_store(src, "good", (32, 32, 32), "none", 16)
    shutil.copy(good, root / "good.gvx")
    shutil.copy(good, root / "Doe, John.gvx")
    os.symlink(good, root / "linked.gvx")
    shutil.copy(good, root / ".tmp.gvx")  # dotfiles (the writer's temporaries) are not counted
    s = server_factory(root)
    c = brickstore.connect(s.addr, timeout=10)
    for _ in range(2):  # each ListVolumes rescans the root
        assert [v.volume_id for v in c.list_volumes()] == ["good"]
    c.close()
    log = s.stderr()
    ids = ("not serving 1 *.gvx file(s) whose name is not a volume id (1 to 128 of A-Z a-z 0-9 "
           "_ - ., not starting with '.'); rename them")
    links = ("not serving 1 *.gvx name(s) that are not regular files (symbolic links are not "
             "followed")
    assert log.count(ids) == 1 and log.count(links) == 1, log
    assert "Doe" not in log and "linked" not in log, log


def _raw_h2():
    # The raw HTTP/2 client of the render node's write-stall tests, which give an answer no
    # flow-control window while answering pings.
    from test_render_service import RawUnaryCall

    return RawUnaryCall


def _wait_for_log():
    from test_render_service import wait_for_log

    return wait_for_log


def _bs_health_request():
    from grpc_health.v1 import health_pb2

    return health_pb2.HealthCheckRequest(service="gvx.brickstore.v1.BrickStore")


_BS = "gvx.brickstore.v1.BrickStore"


@pytest.mark.parametrize("method, request_of, stream", [
    ("GetBrickIndex", lambda: brickstore.pb.GetBrickIndexRequest(volume_id="ct_z"), True),
    ("FetchBricks", lambda: brickstore.pb.FetchBricksRequest(
        volume_id="ct_z", keys=[brickstore.pb.BrickKey(level=0, x=0, y=0, z=0)]), True),
    ("ListVolumes", lambda: brickstore.pb.ListVolumesRequest(), False),
    ("GetVolume", lambda: brickstore.pb.GetVolumeRequest(volume_id="ct_z"), False),
    ("grpc.health.v1.Health/Check", _bs_health_request, False),
])
def test_a_client_that_takes_no_answer_is_ended(stores, server_factory, method, request_of,
                                                stream):
    """A client that answers pings (so keepalive keeps it) but gives a call no flow-control
    window and sets no deadline held the call for as long as it stayed connected: a
    GetBrickIndex or FetchBricks stream blocked in Write with its server thread and its
    --max-streams slot, a unary call's server thread waiting to send the answer. The server
    now ends each such call once a write (or the answer's send) has waited
    --write-stall-timeout-ms: trailers with grpc-status 4 (DEADLINE_EXCEEDED) naming the
    option, the connection left up, one log line naming the method (not the volume). Under
    --max-streams 1 the slot is free again: another stream is served, and so are other calls."""
    s = server_factory(stores, "--max-streams", 1, "--write-stall-timeout-ms", 1000)
    path = method if "/" in method else f"{_BS}/{method}"
    raw = _raw_h2()(s.addr, request_of(), 0, read=False, method=path)
    try:
        ended = raw.wait(raw.ended, 30)
        assert ended, (f"the server did not end the {method} call whose client takes none of "
                       f"its answer ({raw.pings} pings answered)")
        _, why = raw.deadline_exceeded()
        what = f"a {method} message" if stream else f"the {method} answer"
        assert f"{what} could not be sent for 1000 ms" in why, why
        assert "--write-stall-timeout-ms" in why, why
        assert raw.data == b"", raw.data  # nothing of the answer reached the client
        assert raw.gone is None, raw.gone  # the call was ended, not the connection
        line = (f"a {method} stream's message could not be sent for 1000 ms (its client reads "
                f"nothing); stream ended" if stream else
                f" {method} answer could not be sent for 1000 ms (its client reads nothing)")
        log = _wait_for_log()(s, line)  # the line may come just after the trailers
        assert log.count(line) == 1, log
        assert not [x for x in log.splitlines() if "could not be sent" in x and "ct_z" in x], log
        # The one stream slot is free and the server is up: a stream and a unary call succeed
        # while the stalled client stays connected.
        c = brickstore.connect(s.addr, timeout=10)
        try:
            assert len(list(c.fetch_bricks("ct_z", [(0, 0, 0, 0)]))) == 1
            assert sorted(v.volume_id for v in c.list_volumes()) == ["ct_n", "ct_z"]
        finally:
            c.close()
        assert raw.gone is None, raw.gone
    finally:
        raw.close()
    assert s.alive()


@pytest.mark.parametrize("value", ["9", "3600001", " 50", "+50", "0x10", "50ms", ""])
def test_write_stall_timeout_takes_plain_digits_in_range(stores, server_factory, value):
    """--write-stall-timeout-ms is an integer in [10, 3600000], as gvx-render's, written in
    plain digits as the server's other integer flags: anything else exits 2 naming it."""
    s = server_factory(stores, "--write-stall-timeout-ms", value, expect_start=False)
    assert s.wait(timeout=10) == 2
    assert (f"--write-stall-timeout-ms wants an integer in [10, 3600000], not '{value}'"
            in s.stderr()), s.stderr()
