"""What the brick store and render clients share: the channel (TLS when a CA is given, the
message-size options) and the bearer-token metadata, closing and ``with`` support."""

from __future__ import annotations

from typing import Optional

import grpc


def open_channel(addr: str, max_receive: int, tls_ca: Optional[str] = None,
                 tls_server_name: Optional[str] = None) -> grpc.Channel:
    """A channel to ``addr`` ("host:port"); TLS trusting the PEM file ``tls_ca`` when given."""
    options = [("grpc.max_receive_message_length", max_receive),
               ("grpc.max_send_message_length", 16 << 20)]
    if tls_server_name:
        options.append(("grpc.ssl_target_name_override", tls_server_name))
    if tls_ca:
        with open(tls_ca, "rb") as f:
            creds = grpc.ssl_channel_credentials(root_certificates=f.read())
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
