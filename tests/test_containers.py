"""The stack in real containers: docker/build_images.sh builds the images with podman (making
the debian:bookworm-slim base with debootstrap when it is missing), `podman-compose up -d` starts
docker/compose.yaml (gvx-brickstore and a CPU gvx-render on a private network, both listening on
0.0.0.0 there with TLS + bearer token; only the render node's port published, on 127.0.0.1), and
the host drives it with ``gvx_client.render`` through that port: list volumes, a streamed session
until converged, compared with ``gvx-snap --device cpu`` of the same store and view (RMS within
1/255). Also: wrong or missing token and plaintext are refused, the brick store's port is not
published, the services run as the unprivileged user with the stores read-only.

Skipped (with the reason) when podman, podman-compose or debootstrap is missing, unless
GVX_REQUIRE_CONTAINERS=1, which makes that a failure. Every wait is bounded; containers,
network and temporary files go away at the end even when a test fails."""

import json
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from PIL import Image

from conftest import BUILD, ROOT, phantom_store, run, self_signed_pem, tool
from gvx_client import render

DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
TOKEN_LEN = 32
SIZE = (128, 128)
TIMINGS = {}


def _require():
    missing = [t for t in ("podman", "podman-compose", "debootstrap") if shutil.which(t) is None]
    if missing:
        why = (f"{', '.join(missing)} not installed (Debian: apt-get install podman podman-compose "
               "runc debootstrap golang-github-containernetworking-plugin-dnsname, or `make apt`)")
        if os.environ.get("GVX_REQUIRE_CONTAINERS") == "1":
            pytest.fail(f"GVX_REQUIRE_CONTAINERS=1 but {why}")
        pytest.skip(why)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _secrets(folder: Path):
    """A self-signed certificate for the names the services are reached by, its key, and a
    random bearer token; readable by the containers' unprivileged user."""
    folder.mkdir(mode=0o755)
    pem, key = self_signed_pem(("brickstore", "render", "localhost"), common_name="gvx-test")
    (folder / "tls.crt").write_bytes(pem)
    (folder / "ca.crt").write_bytes(pem)
    (folder / "tls.key").write_bytes(key)
    token = os.urandom(TOKEN_LEN // 2).hex()
    (folder / "token").write_text(token + "\n")
    for f in folder.iterdir():
        f.chmod(0o644)  # the containers run as uid 10001; the folder is in a private tmp dir
    return token


def _make_store(work: Path, stores: Path):
    phantom_store(work, "ct_a", codec="zstd", seed=1, out=stores / "ct_a.gvx")
    for p in [stores, *stores.rglob("*")]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    # A store the containers' user may not read (the host's owner only): skipped, with the
    # reason in the log.
    shutil.copy(stores / "ct_a.gvx", stores / "private.gvx")
    (stores / "private.gvx").chmod(0o600)


class Stack:
    def __init__(self, project, env, port, token, stores, work):
        self.project, self.env, self.port, self.token = project, env, port, token
        self.stores, self.work = stores, work
        self.ca = str(env["GVX_SECRETS"] + "/ca.crt")

    def podman(self, *args, timeout=60, check=True):
        return subprocess.run(["podman", *args], env=self.env, capture_output=True, text=True,
                              timeout=timeout, check=check)

    def compose(self, *args, timeout=180, check=True):
        return subprocess.run(["podman-compose", "-p", self.project, "-f", str(COMPOSE), *args],
                              env=self.env, capture_output=True, text=True, timeout=timeout,
                              check=check)

    def containers(self):
        r = self.podman("ps", "-a", "--filter", f"label=io.podman.compose.project={self.project}",
                        "--format", "{{.Names}}", check=False)
        return r.stdout.split()

    def container(self, service):
        names = [n for n in self.containers() if n.startswith(f"{self.project}_{service}_")]
        assert names, f"no container for {service}: {self.containers()}"
        return names[0]

    def logs(self):
        out = []
        for n in self.containers():
            r = self.podman("logs", n, check=False, timeout=20)
            out.append(f"--- {n}\n{r.stdout}{r.stderr}")
        return "\n".join(out)

    def connect(self, token="default", tls=True, timeout=30):
        return render.connect(f"127.0.0.1:{self.port}",
                              token=self.token if token == "default" else token,
                              tls_ca=self.ca if tls else None, timeout=timeout)

    def down(self):
        try:
            self.compose("down", "-t", "5", timeout=120, check=False)
        finally:  # whatever podman-compose left behind
            for n in self.containers():
                self.podman("rm", "-f", "-t", "2", n, check=False, timeout=60)
            nets = self.podman("network", "ls", "--format", "{{.Name}}", check=False).stdout.split()
            for net in nets:
                if net.startswith(f"{self.project}_"):
                    self.podman("network", "rm", "-f", net, check=False)


def _wait_healthy(stack, deadline_s=90):
    """Both health checks pass and the render node answers ListVolumes through the published
    port with a connected brick store; bounded."""
    deadline = time.monotonic() + deadline_s
    last = ""
    while time.monotonic() < deadline:
        ok = True
        for svc in ("brickstore", "render"):
            r = stack.podman("healthcheck", "run", stack.container(svc), check=False, timeout=20)
            if "is not running" in r.stderr:  # it exited: no point in waiting
                raise AssertionError(f"{svc} container exited:\n{stack.logs()}")
            if r.returncode != 0:
                ok, last = False, f"{svc} health check: {r.stdout}{r.stderr}"
        if ok:
            c = stack.connect(timeout=5)
            try:
                if [v.volume_id for v in c.list_volumes()] == ["ct_a"]:
                    return
                last = "volume list not yet complete"
            except grpc.RpcError as e:
                last = f"ListVolumes: {e.code()} {e.details()}"
            finally:
                c.close()
        time.sleep(1)
    raise AssertionError(f"stack not healthy within {deadline_s} s: {last}\n{stack.logs()}")


def _untag(images, env):
    """Removes this run's tags; the layers stay where another tag (:latest) shares them."""
    subprocess.run(["podman", "rmi", "--ignore", *images], env=env, capture_output=True,
                   timeout=120, check=False)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    _require()
    work = tmp_path_factory.mktemp("containers")
    stores = work / "stores"
    stores.mkdir()
    _make_store(work, stores)
    token = _secrets(work / "secrets")
    # Images of a tag of this run's own: the test neither runs nor replaces the :latest images
    # that `podman-compose up` runs for the user (or another run's, on a shared machine).
    tag = f"test{os.getpid()}"
    env = {**os.environ, "CONTAINERS_CONF": str(DOCKER / "containers.conf"),
           "GVX_STORES": str(stores), "GVX_SECRETS": str(work / "secrets"), "GVX_IMAGE_TAG": tag}
    t0 = time.monotonic()
    r = subprocess.run(["bash", str(DOCKER / "build_images.sh"), str(BUILD)], env=env,
                       capture_output=True, text=True, timeout=900)
    images = [f"localhost/{name}:{tag}" for name in ("gvx-render", "gvx-brickstore", "gvx-base")]
    if r.returncode != 0:
        _untag(images, env)
    assert r.returncode == 0, f"build_images.sh failed:\n{r.stdout}\n{r.stderr}"
    TIMINGS["build_images"] = time.monotonic() - t0
    port = _free_port()
    env["GVX_RENDER_PORT"] = str(port)
    s = Stack(f"gvxtest{os.getpid()}", env, port, token, stores, work)
    try:
        t1 = time.monotonic()
        r = s.compose("up", "-d", check=False)
        assert r.returncode == 0, f"podman-compose up failed:\n{r.stdout}\n{r.stderr}"
        _wait_healthy(s)
        TIMINGS["up_to_healthy"] = time.monotonic() - t1
        yield s
    finally:
        t2 = time.monotonic()
        s.down()
        TIMINGS["down"] = time.monotonic() - t2
        shutil.rmtree(work / "secrets", ignore_errors=True)  # the throwaway key and token
        _untag(images, env)
        print("\ntest_containers timings (s): "
              + ", ".join(f"{k} {v:.1f}" for k, v in TIMINGS.items()))
        assert not s.containers(), "containers left behind"


def test_stream_through_container_matches_gvx_snap(stack, tmp_path):
    c = stack.connect()
    try:
        assert c.health() == "SERVING"
        assert [v.volume_id for v in c.list_volumes()] == ["ct_a"]
        with c.open_session("ct_a") as s:
            assert list(s.info.volume.dims) == [64, 64, 64]
            seq = s.set_view(size=SIZE, view="anterior", quality=2.0)
            frames = []
            deadline = time.monotonic() + 60
            for f in s.frames(timeout=60):
                frames.append(f)
                if f.converged or time.monotonic() > deadline:
                    break
    finally:
        c.close()
    last = frames[-1]
    assert last.converged and last.sequence == seq, "no converged frame"
    assert last.rgba.shape == (SIZE[1], SIZE[0], 4)
    # The bricks came from the brick store container over the private network.
    assert last.stats.brickstore_connected and last.stats.misses == 0
    assert sum(f.stats.bytes_fetched for f in frames) > 0
    out = tmp_path / "core.png"
    run([tool("gvx-snap"), stack.stores / "ct_a.gvx", "-o", out, "--size", "128x128",
         "--view", "anterior", "--quality", "2", "--device", "cpu"])
    want = np.asarray(Image.open(out).convert("RGB")).astype(np.float64)
    got = last.rgba[:, :, :3].astype(np.float64)
    rms = float(np.sqrt(np.mean((got - want) ** 2)))
    assert rms <= 1.0, f"RMS {rms:.3f} (of 255) against gvx-snap"
    assert want.mean() > 5  # not an empty picture


def test_auth_and_exposure(stack):
    for token in (None, "wrong-token-0123456789abcdef"):
        c = stack.connect(token=token, timeout=10)
        try:
            with pytest.raises(grpc.RpcError) as e:
                c.list_volumes()
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        finally:
            c.close()
    c = stack.connect(tls=False, timeout=3)  # plaintext to the TLS port
    try:
        with pytest.raises(grpc.RpcError) as e:
            c.list_volumes()
        assert e.value.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
    finally:
        c.close()
    # Only the render node's port is published, and only on 127.0.0.1.
    rn = stack.podman("port", stack.container("render")).stdout.split()
    assert rn == ["50052/tcp", "->", f"127.0.0.1:{stack.port}"], rn
    assert stack.podman("port", stack.container("brickstore")).stdout.strip() == ""


def test_unprivileged_and_read_only(stack):
    for svc in ("brickstore", "render"):
        name = stack.container(svc)
        assert stack.podman("exec", name, "id", "-u").stdout.strip() == "10001"
        for path in ("/stores/x", "/secrets/x", "/x"):  # each refused on its own
            r = stack.podman("exec", name, "touch", path, check=False)
            assert r.returncode != 0, (svc, path)
            r = stack.podman("exec", name, "test", "-e", path, check=False)
            assert r.returncode != 0, (svc, path, "exists")
    info = json.loads(stack.podman("inspect", stack.container("brickstore")).stdout)[0]
    # compose.yaml runs the images of GVX_IMAGE_TAG (it ran :latest whatever was built).
    tag = stack.env["GVX_IMAGE_TAG"]
    assert info["ImageName"] == f"localhost/gvx-brickstore:{tag}", info["ImageName"]
    render_info = json.loads(stack.podman("inspect", stack.container("render")).stdout)[0]
    assert render_info["ImageName"] == f"localhost/gvx-render:{tag}", render_info["ImageName"]
    mounts = {m["Destination"]: m["RW"] for m in info["Mounts"]}
    assert mounts == {"/stores": False, "/secrets": False}, mounts
    assert info["HostConfig"]["ReadonlyRootfs"] is True
    r = stack.podman("exec", stack.container("brickstore"), "ls", "/stores")
    assert r.stdout.split() == ["ct_a.gvx", "private.gvx"]
    log = stack.logs()
    # Without root or CAP_DAC_OVERRIDE the service cannot read a 0600 store, and says so.
    assert "skipping private: /stores/private.gvx: cannot open: Permission denied" in log, log
    assert "listening on 0.0.0.0:50051" in log and "TLS, bearer token required" in log
    assert "brick store connected" in log or "brick store brickstore:50051 connected" in log
    assert stack.token not in log
