"""Shared fixtures: where the C++ build is, a helper to run its tools, a server process that
waits for its "listening" line (``Proc``), small phantom stores (``phantom_store``), a self-signed certificate for the TLS tests and a small
certificate authority (``Pki``) for mutual TLS."""

import datetime
import importlib
import ipaddress
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUILD = Path(os.environ.get("GVX_BUILD", ROOT / "build"))


def tool(name: str) -> str:
    path = BUILD / name
    if not path.exists():
        # make test sets GVX_REQUIRE_TOOLS=1: a tool that was not built fails the test rather
        # than skipping it (a green run must have tested everything).
        if os.environ.get("GVX_REQUIRE_TOOLS") == "1":
            pytest.fail(f"GVX_REQUIRE_TOOLS=1 but {name} is not built in {BUILD}")
        pytest.skip(f"{name} not built in {BUILD}")
    return str(path)


def require_module(name: str):
    """The module ``name``, as pytest.importorskip; under make test (GVX_REQUIRE_TOOLS=1) a
    missing one fails the test instead: make test installs requirements.txt into the venv it
    runs, so a package it lacks is one that requirements.txt does not name."""
    if os.environ.get("GVX_REQUIRE_TOOLS") == "1":
        try:
            return importlib.import_module(name)
        except ImportError as e:
            pytest.fail(f"GVX_REQUIRE_TOOLS=1 but {name} cannot be imported ({e}); is it in "
                        "requirements.txt?")
    return pytest.importorskip(name)


def run(args, check=True, **kw):
    """Runs a tool, returning CompletedProcess with text output."""
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, check=check, **kw)


def signal_while_writing(argv, folder, pattern, sig, timeout, attempts=5):
    """Runs argv with `sig` at its default disposition, sends it `sig` while it writes its
    temporary (a file matching `pattern` in `folder`), and returns its exit status. A shell that
    runs the tests in the background hands them SIGINT ignored, and a tool rightly leaves an
    ignored signal ignored: a small Python resets it and execs the tool (a default disposition
    survives exec; preexec_fn is unsafe once the test process has threads).

    "While it writes" is made certain, not left to the scheduler: once the temporary appears the
    tool is stopped (SIGSTOP) and `folder` is looked at while nothing moves. The temporary still
    there and every other file as it was before the run means the write is under way; `sig` is
    sent then, and the tool handles it as it continues, before anything else. A tool found past
    that point (a busy machine may not run this loop until the write is over: renamed, or the
    tool gone) is let go; the folder is put back as it was and the run tried again, up to
    `attempts` times, and then the test is skipped rather than failed. No temporary within
    `timeout` s fails the test."""
    reset = (f"import os, signal, sys; signal.signal({int(sig)}, signal.SIG_DFL); "
             "os.execv(sys.argv[1], sys.argv[1:])")
    before = {f.name: f.read_bytes() for f in folder.iterdir() if f.is_file()}
    assert all(f.is_file() for f in folder.iterdir()), "signal_while_writing keeps plain files only"

    def untouched():  # apart from the temporaries of `pattern`
        now = {f.name for f in folder.iterdir()} - {f.name for f in folder.glob(pattern)}
        return now == set(before) and all((folder / n).read_bytes() == b for n, b in before.items())

    for attempt in range(attempts):
        p = subprocess.Popen([sys.executable, "-c", reset, *[str(a) for a in argv]],
                             stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout
        while not list(folder.glob(pattern)) and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        if p.poll() is None and not list(folder.glob(pattern)):
            p.kill()
            p.wait()
            pytest.fail(f"{argv[0]} wrote no {pattern} within {timeout} s")
        if p.poll() is None:
            os.kill(p.pid, signal.SIGSTOP)
            _, status = os.waitpid(p.pid, os.WUNTRACED)  # every thread stopped, or the tool gone
            if os.WIFSTOPPED(status):
                caught = bool(list(folder.glob(pattern))) and untouched()
                if caught:
                    os.kill(p.pid, sig)  # pending until SIGCONT, then handled first
                os.kill(p.pid, signal.SIGCONT)
                if caught:
                    return p.wait(timeout=timeout)
            else:
                p.returncode = os.waitstatus_to_exitcode(status)
        p.wait(timeout=timeout)  # finished before it could be caught writing: put back, again
        for f in folder.iterdir():
            if f.name not in before:
                f.unlink()
        for n, b in before.items():
            if (folder / n).read_bytes() != b:
                (folder / n).write_bytes(b)
    pytest.skip(f"{argv[0]} finished its write before it could be signalled, {attempts} times")


def phantom_store(work, name, dims=(64, 64, 64), codec=None, brick=16, seed=None, extra=(),
                  out=None):
    """gvx-phantom into work/NAME.raw, pre-filtered by gvx-prefilter into `out` (default
    work/NAME.gvx) with bricks of `brick`; codec and seed are the tools' defaults when None."""
    raw = work / f"{name}.raw"
    seed_args = ["--seed", seed] if seed is not None else []
    run([tool("gvx-phantom"), "--dims", ",".join(map(str, dims)), *seed_args, "--quiet", "-o", raw])
    out = out or work / f"{name}.gvx"
    codec_args = ["--codec", codec] if codec is not None else []
    run([tool("gvx-prefilter"), raw, "-o", out, "--brick", brick, *codec_args, "--quiet", *extra])
    return out


def psnr(a, b):
    """PSNR (dB) of two 8-bit images, capped at 180 dB for identical ones."""
    import numpy as np

    diff = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    rms = np.sqrt(np.mean(diff ** 2)) / 255.0
    return float(20 * np.log10(1 / max(rms, 1e-9)))


def store_geometry(path):
    """A store's centre (LPS mm) and its extent along x, y, z (mm; an axis-aligned volume),
    read with the independent reader (gvx_client.store)."""
    import numpy as np
    from gvx_client.store import Store

    st = Store(str(path))
    m = np.asarray(st.patient_matrix, dtype=np.float64).reshape(4, 4)
    centre = (m @ np.array([(d - 1) / 2 for d in st.dims] + [1.0]))[:3]
    return centre, np.abs(m[:3, :3] @ np.array(st.dims, dtype=np.float64))


# The servers' start line: "listening on ADDR port N (" on TCP (N the port bound), "listening
# on unix socket PATH (" on a unix socket (PATH absolute); see docs/protocol.md, "Security".
LISTENING = re.compile(r"listening on (?:\S+ port (\d+)|unix socket (.+?)) \((?:TLS|plaintext)")


class Proc:
    """A server process whose stderr goes to a file; waits for its "listening ..." line (a TCP
    port, or a unix socket's path)."""

    def __init__(self, argv, log, expect_start=True, **popen_kw):
        self.log = Path(log)
        self.logf = open(self.log, "ab")
        self.proc = subprocess.Popen([str(a) for a in argv], stdout=subprocess.DEVNULL,
                                     stderr=self.logf, **popen_kw)
        self.port = None
        self.socket = None  # the unix socket's path, for a server on one
        if not expect_start:
            return
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            m = LISTENING.findall(self.stderr())
            if m:
                port, self.socket = m[-1]
                self.port = int(port) if port else None
                self.socket = self.socket or None
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.02)
        self.stop()
        raise RuntimeError(f"{argv[0]} did not start:\n{self.stderr()}")

    @property
    def addr(self):
        return f"unix:{self.socket}" if self.socket else f"127.0.0.1:{self.port}"

    def stderr(self):
        return self.log.read_text(errors="replace")

    def wait(self, timeout=10):
        return self.proc.wait(timeout=timeout)

    def alive(self):
        return self.proc.poll() is None

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if not self.logf.closed:
            self.logf.close()


@pytest.fixture
def tools():
    return tool


def self_signed_pem(dns_names=("localhost",), common_name="localhost"):
    """A self-signed CA certificate for ``dns_names`` and 127.0.0.1, and its private key, as
    PEM bytes (cert, key)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    key, b = _cert_builder(common_name)
    alt = [x509.DNSName(n) for n in dns_names] + [x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    cert = (
        b.add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    return _pem_cert(cert), _pem_key(key)


def _cert_builder(common_name, issuer=None):
    """A fresh P-256 key and a certificate builder for it: subject ``common_name``, issued by
    ``issuer`` (an x509.Name; None: self-issued), valid from 5 minutes ago for a day."""
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    now = datetime.datetime.now(datetime.timezone.utc)
    b = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(issuer or name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
    )
    return key, b


def _pem_key(key):
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def self_signed(tmp_path):
    """cert.pem and key.pem for localhost / 127.0.0.1 in ``tmp_path``; returns their paths."""
    cert, key = self_signed_pem()
    cert_f, key_f = tmp_path / "cert.pem", tmp_path / "key.pem"
    cert_f.write_bytes(cert)
    key_f.write_bytes(key)
    return cert_f, key_f


class Pki:
    """A small certificate authority for the mutual-TLS tests: ``ca`` (the CA certificate that
    servers trust for client certificates and clients trust for servers), ``server_cert`` /
    ``server_key`` (localhost, 127.0.0.1), ``client_cert`` / ``client_key`` (a client
    certificate it signed) and ``rogue_cert`` / ``rogue_key`` (a client certificate of another,
    untrusted CA). All are PEM file paths under the folder given."""

    def __init__(self, folder):
        folder.mkdir(parents=True, exist_ok=True)
        ca_cert, ca_key = _make_ca("gvx-test-ca")
        rogue_ca, rogue_ca_key = _make_ca("gvx-rogue-ca")
        self.ca = _write(folder / "ca.pem", _pem_cert(ca_cert))
        items = {
            "server": _issue(ca_cert, ca_key, "localhost", server=True),
            "client": _issue(ca_cert, ca_key, "gvx-test-client", server=False),
            "rogue": _issue(rogue_ca, rogue_ca_key, "gvx-rogue-client", server=False),
        }
        for name, (cert, key) in items.items():
            setattr(self, f"{name}_cert", _write(folder / f"{name}.pem", cert))
            setattr(self, f"{name}_key", _write(folder / f"{name}-key.pem", key))


def _write(path, data):
    path.write_bytes(data)
    return path


def _pem_cert(cert):
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _make_ca(common_name):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    key, b = _cert_builder(common_name)
    cert = (
        b.add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def _issue(ca_cert, ca_key, common_name, server):
    """A leaf certificate signed by the CA: for a server (localhost, 127.0.0.1, serverAuth) or
    a client (clientAuth); returns PEM (cert, key)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key, b = _cert_builder(common_name, issuer=ca_cert.subject)
    b = (
        b.add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH if server
                                              else ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
    )
    if server:
        b = b.add_extension(x509.SubjectAlternativeName(
            [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False)
    cert = b.sign(ca_key, hashes.SHA256())
    return _pem_cert(cert), _pem_key(key)
