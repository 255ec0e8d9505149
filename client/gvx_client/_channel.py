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


# Reconnect back-off: gRPC's default grows to 120 s, so a client whose server was down for 20 s
# or more kept failing for 8-14 s after the server was back; at most 2 s here.
RECONNECT_BACKOFF_MS = (500, 2000)  # initial, max


def open_channel(addr: str, max_receive: int, tls_ca: Optional[str] = None,
                 tls_server_name: Optional[str] = None, tls_cert: Optional[str] = None,
                 tls_key: Optional[str] = None, keepalive_ms: Optional[int] = None) -> grpc.Channel:
    """A channel to ``addr`` ("host:port"). TLS when ``tls_ca`` (PEM file of the CA to trust;
    without it the system's roots) or a client certificate is given; ``tls_cert`` and
    ``tls_key`` (PEM files, together) are the client certificate presented for mutual TLS.
    ``keepalive_ms``: ping the server that often during calls (10 s for the answer), so that a
    stream from a server whose host vanished ends instead of waiting for ever; None: no pings
    (a server that does not allow them answers too many with GOAWAY)."""
    options = [("grpc.max_receive_message_length", max_receive),
               ("grpc.max_send_message_length", 16 << 20),
               # (not min_reconnect_backoff_ms: gRPC takes it as each connection attempt's
               # timeout too, and 500 ms would fail a slow TLS handshake)
               ("grpc.initial_reconnect_backoff_ms", RECONNECT_BACKOFF_MS[0]),
               ("grpc.max_reconnect_backoff_ms", RECONNECT_BACKOFF_MS[1])]
    if keepalive_ms:
        options += [("grpc.keepalive_time_ms", int(keepalive_ms)),
                    ("grpc.keepalive_timeout_ms", 10000),
                    ("grpc.keepalive_permit_without_calls", 0)]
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


def token_problem(token: str) -> Optional[str]:
    """Why ``token`` cannot be sent as ``authorization: Bearer <token>``, or None. gRPC takes
    only printable ASCII in a text header value; anything else failed every call with
    INTERNAL "Invalid metadata" (and a log line of gRPC's own), never reaching the server."""
    bad = next((c for c in token if not " " <= c <= "~"), None)
    if bad is not None:
        return (f"the token holds {bad!r}: only printable ASCII can travel in the authorization "
                "header")
    return None


class GrpcClient:
    """A channel, a stub over it, the call timeout and the bearer token as call metadata."""

    def __init__(self, channel: grpc.Channel, stub, token: Optional[str], timeout: float):
        why = token_problem(token) if token else None
        if why:
            channel.close()
            raise ValueError(why)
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
