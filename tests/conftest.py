"""Shared fixtures: where the C++ build is, a helper to run its tools, and a self-signed
certificate for the TLS tests."""

import datetime
import ipaddress
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUILD = Path(os.environ.get("GVX_BUILD", ROOT / "build"))


def tool(name: str) -> str:
    path = BUILD / name
    if not path.exists():
        pytest.skip(f"{name} not built in {BUILD}")
    return str(path)


def run(args, check=True, **kw):
    """Runs a tool, returning CompletedProcess with text output."""
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, check=check, **kw)


@pytest.fixture
def tools():
    return tool


def self_signed_pem(dns_names=("localhost",), common_name="localhost"):
    """A self-signed CA certificate for ``dns_names`` and 127.0.0.1, and its private key, as
    PEM bytes (cert, key)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    now = datetime.datetime.now(datetime.timezone.utc)
    alt = [x509.DNSName(n) for n in dns_names] + [x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    return (cert.public_bytes(serialization.Encoding.PEM),
            key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                              serialization.NoEncryption()))


def self_signed(tmp_path):
    """cert.pem and key.pem for localhost / 127.0.0.1 in ``tmp_path``; returns their paths."""
    cert, key = self_signed_pem()
    cert_f, key_f = tmp_path / "cert.pem", tmp_path / "key.pem"
    cert_f.write_bytes(cert)
    key_f.write_bytes(key)
    return cert_f, key_f
