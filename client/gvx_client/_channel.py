"""What the brick store and render clients share: the channel (TLS when a CA or a client
certificate is given, the message-size options) and the bearer-token metadata, closing and
``with`` support."""

from __future__ import annotations

from typing import Optional

import grpc


def _read(path: Optional[str]) -> Optional[bytes]:
    if not path:
        return None
    with open(path, "rb") as f:
        return f.read()


def open_channel(addr: str, max_receive: int, tls_ca: Optional[str] = None,
                 tls_server_name: Optional[str] = None, tls_cert: Optional[str] = None,
                 tls_key: Optional[str] = None) -> grpc.Channel:
    """A channel to ``addr`` ("host:port"). TLS when ``tls_ca`` (PEM file of the CA to trust;
    without it the system's roots) or a client certificate is given; ``tls_cert`` and
    ``tls_key`` (PEM files, together) are the client certificate presented for mutual TLS."""
    options = [("grpc.max_receive_message_length", max_receive),
               ("grpc.max_send_message_length", 16 << 20)]
    if tls_server_name:
        options.append(("grpc.ssl_target_name_override", tls_server_name))
    if bool(tls_cert) != bool(tls_key):
        raise ValueError("a client certificate needs both tls_cert and tls_key")
    if tls_ca or tls_cert:
        creds = grpc.ssl_channel_credentials(root_certificates=_read(tls_ca),
                                             private_key=_read(tls_key),
                                             certificate_chain=_read(tls_cert))
        return grpc.secure_channel(addr, creds, options=options)
    return grpc.insecure_channel(addr, options=options)


class GrpcClient:
    """A channel, a stub over it, the call timeout and the bearer token as call metadata."""

    def __init__(self, channel: grpc.Channel, stub, token: Optional[str], timeout: float):
        self.channel = channel
        self.stub = stub
        self.timeout = timeout
        self._md = (("authorization", f"Bearer {token}"),) if token else None

    def close(self) -> None:
        self.channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
