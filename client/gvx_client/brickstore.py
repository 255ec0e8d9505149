"""Client of the GVX brick store service (``gvx.brickstore.v1``), for tests, scripts and
benchmarks. No VTK.

>>> bs = connect("127.0.0.1:50051")                        # doctest: +SKIP
>>> vol = bs.get_volume(bs.list_volumes()[0].volume_id)    # doctest: +SKIP
>>> for key, codec, data in bs.fetch_bricks(vol.volume_id, [(0, 0, 0, 0)]):  # doctest: +SKIP
...     pass

``fetch_bricks`` yields the payloads exactly as stored (``codec`` 0 none, 1 lz4, 2 zstd; empty
``data`` for constant bricks, whose value is in the index); ``decode`` turns one into voxels.
Stores with extremes (``VolumeInfo.variants`` == 3) also serve the ``"max"`` and ``"min"``
pyramids (``variant=``). A client object is thread-safe (one gRPC channel, shared by threads).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Iterator, List, Optional, Sequence, Tuple

import grpc
import numpy as np

from gvx_client._channel import GrpcClient, open_channel
from gvx_client._proto import brickstore_pb2 as pb
from gvx_client._proto import brickstore_pb2_grpc as pb_grpc
from gvx_client.store import (_ENTRY, CONSTANT, VARIANTS, Level, brick_geometry_in_bounds,
                              _pyramid, constant_brick, crc32c, decode_payload,
                              level_position)

MAX_MESSAGE_BYTES = 256 << 20
# Stores and the wire are little-endian whatever the host (docs/brick-format.md).
_DTYPES = {1: np.dtype("u1"), 2: np.dtype("<i2"), 3: np.dtype("<u2"), 4: np.dtype("<f4")}

Key = Tuple[int, int, int, int]


class BrickFetchError(RuntimeError):
    """One brick could not be read by the server (``code`` is a grpc.StatusCode)."""

    def __init__(self, key: Key, code: grpc.StatusCode, message: str):
        super().__init__(f"brick {key}: {code.name}: {message}")
        self.key, self.code = key, code


@dataclass
class VolumeInfo:
    """What GetVolume says about one volume; ``entries`` uses the dtype of ``store.Store``."""

    volume_id: str
    dtype: np.dtype
    dims: tuple
    patient_matrix: np.ndarray
    brick_size: int
    apron: int
    levels: List[Level]
    brick_count: int
    value_min: float
    value_max: float
    window_center: float
    window_width: float
    metadata_json: str
    decoded_brick_bytes: int
    index_crc32c: int
    rescale_slope: float = 1.0
    rescale_intercept: float = 0.0
    entries: Optional[np.ndarray] = field(default=None, repr=False)
    variants: int = 1  # pyramids served: 1 (mean) or 3 (mean, max, min); ``entries`` holds all
    # The store's identity (Volume.header_crc32c): pass it as ``expect_header_crc32c`` to fetch
    # from this store only, never from one written since under the same id. 0 from old servers.
    header_crc32c: int = 0

    @property
    def num_levels(self) -> int:
        return len(self.levels)

    @property
    def side(self) -> int:
        return self.brick_size + 2 * self.apron

    def index(self, level: int, x: int, y: int, z: int, variant: str = "mean") -> int:
        """Position of the brick's entry in ``entries`` (variant-major, as in the file)."""
        v = VARIANTS.index(variant)
        if v >= self.variants:
            raise KeyError(f"{self.volume_id}: no {variant} pyramid")
        return v * self.brick_count + level_position(self.levels, level, x, y, z, self.volume_id)


_CODE_BY_VALUE = {c.value[0]: c for c in grpc.StatusCode}


class BrickStreamError(RuntimeError):
    """A FetchBricks stream that is not one payload per key in the order asked: it ended early
    (without an error status) or sent a payload of another key, ordinal or variant."""


class BrickIndexError(RuntimeError):
    """The brick index a server sent is not the one it describes (wrong size, CRC mismatch,
    chunks out of order): nothing of it is used."""


def _check_geometry(volume_id: str, v) -> List[Level]:
    """The levels of a Volume message, checked as the render node checks them: a known dtype,
    and levels, brick count and decoded brick size that follow from the dims and brick size.
    ``VolumeInfo.index`` goes by the levels' ``first``, so a wrong one would pick other
    bricks' entries; an unknown dtype was a bare KeyError."""
    if v.dtype not in _DTYPES or len(v.dims) != 3 or len(v.patient_matrix) != 16:
        raise RuntimeError(f"{volume_id}: malformed Volume message (dtype {v.dtype}, "
                           f"{len(v.dims)} dims, {len(v.patient_matrix)} matrix numbers)")
    if 0 in v.dims:
        raise RuntimeError(f"{volume_id}: volume dims {tuple(v.dims)} have a zero side")
    try:
        levels, count = _pyramid(tuple(v.dims), v.brick_size, volume_id)
    except ValueError as e:
        raise RuntimeError(str(e)) from None
    sent = [Level(tuple(l.dims), tuple(l.bricks), l.first) for l in v.levels]
    if sent != levels or v.brick_count != count:
        raise RuntimeError(f"{volume_id}: volume levels or brick count do not match its dims "
                           f"{tuple(v.dims)} and brick size {v.brick_size}")
    side = v.brick_size + 2 * v.apron
    if v.decoded_brick_bytes != side**3 * np.dtype(_DTYPES[v.dtype]).itemsize:
        raise RuntimeError(f"{volume_id}: decoded brick size {v.decoded_brick_bytes} does not "
                           f"match the geometry")
    return levels


def _join_index_chunks(volume_id: str, chunks, expected: int) -> bytes:
    """The index bytes of a GetBrickIndex stream, each chunk checked to start where the ones
    before it end (``BrickIndexChunk.first``) and to hold whole entries. A stream that sends
    more than the ``expected`` bytes the volume's geometry allows is refused at the chunk that
    passes it and cancelled, so that a server that is not GVX's cannot make this client hold
    more than that and one message."""
    parts, received = [], 0
    try:
        for c in chunks:
            if c.first != received:
                raise BrickIndexError(f"{volume_id}: brick index chunks out of order (a chunk "
                                      f"starts at entry {c.first}, {received} entries received)")
            if len(c.index_entries) % _ENTRY.itemsize:
                raise BrickIndexError(f"{volume_id}: a brick index chunk of "
                                      f"{len(c.index_entries)} bytes is not whole "
                                      f"{_ENTRY.itemsize}-byte entries")
            have = received * _ENTRY.itemsize + len(c.index_entries)
            if have > expected:
                raise BrickIndexError(f"{volume_id}: the brick index stream sent more than the "
                                      f"{expected} bytes of the volume's index ({have} bytes "
                                      "received); stream cancelled")
            parts.append(c.index_entries)
            received += len(c.index_entries) // _ENTRY.itemsize
    except BrickIndexError:
        chunks.cancel()
        raise
    return b"".join(parts)


class BrickStoreClient(GrpcClient):
    """A connection to one gvx-brickstore. Use :func:`connect`."""

    def __init__(self, channel: grpc.Channel, token: Optional[str] = None, timeout: float = 30.0):
        super().__init__(channel, pb_grpc.BrickStoreStub(channel), token, timeout)

    def list_volumes(self) -> list:
        """Every volume served, as ``VolumeSummary`` messages sorted by id."""
        resp = self.stub.ListVolumes(pb.ListVolumesRequest(), timeout=self.timeout, metadata=self._md)
        return list(resp.volumes)

    def get_volume_message(self, volume_id: str, omit_index: bool = False,
                           all_variants: bool = False):
        return self.stub.GetVolume(
            pb.GetVolumeRequest(volume_id=volume_id, omit_index=omit_index,
                                all_variants=all_variants),
            timeout=self.timeout,
            metadata=self._md,
        )

    def get_volume(self, volume_id: str, all_variants: bool = True) -> VolumeInfo:
        """Geometry and the whole brick index (fetched in chunks if it was not inlined): every
        variant's, or with ``all_variants=False`` the mean's alone (what older clients get).
        An index that is not the one the server announced (its size, ``index_crc32c``, the
        chunks' ``first``) is a :class:`BrickIndexError` naming the volume."""
        v = self.get_volume_message(volume_id, all_variants=all_variants)
        # A store's bounds (docs/brick-format.md): a server that is not GVX's must not make this
        # client size a brick (np.full of a constant one) from an unbounded side.
        if not brick_geometry_in_bounds(v.brick_size, v.apron):
            raise RuntimeError(f"{volume_id}: brick size {v.brick_size} or apron {v.apron} "
                               "outside what a store can hold")
        levels = _check_geometry(volume_id, v)
        # A server that predates variants sends neither the count nor all_variants: the mean only.
        variants = max(1, v.variants) if v.all_variants else 1
        if variants not in (1, len(VARIANTS)):
            raise RuntimeError(f"{volume_id}: volume has {variants} variants (1 or "
                               f"{len(VARIANTS)})")
        expected = variants * v.brick_count * _ENTRY.itemsize
        if v.index_inline:
            raw = v.index_entries
        else:
            # The index of the store GetVolume described, not of one renamed over it since.
            chunks = self.stub.GetBrickIndex(
                pb.GetBrickIndexRequest(volume_id=volume_id, all_variants=all_variants,
                                        expect_header_crc32c=v.header_crc32c),
                timeout=self.timeout, metadata=self._md
            )
            raw = _join_index_chunks(volume_id, chunks, expected)
        if len(raw) != expected:
            raise BrickIndexError(f"{volume_id}: index has {len(raw)} bytes, expected "
                                  f"{variants * v.brick_count} entries of {_ENTRY.itemsize}")
        # The CRC the server took of the index it meant to send: bytes damaged or reassembled
        # in the wrong order would otherwise become entries that point at other bricks.
        crc = crc32c(raw)
        if crc != v.index_crc32c:
            raise BrickIndexError(f"{volume_id}: brick index fails its CRC-32C (0x{crc:08x} "
                                  f"received, 0x{v.index_crc32c:08x} announced)")
        entries = np.frombuffer(raw, dtype=_ENTRY)
        return VolumeInfo(
            volume_id=v.volume_id,
            dtype=np.dtype(_DTYPES[v.dtype]),
            dims=tuple(v.dims),
            patient_matrix=np.array(v.patient_matrix, dtype=np.float64).reshape(4, 4),
            brick_size=v.brick_size,
            apron=v.apron,
            levels=levels,
            brick_count=v.brick_count,
            value_min=v.value_min,
            value_max=v.value_max,
            window_center=v.window_center,
            window_width=v.window_width,
            metadata_json=v.metadata_json,
            decoded_brick_bytes=v.decoded_brick_bytes,
            index_crc32c=v.index_crc32c,
            rescale_slope=v.rescale_slope,
            rescale_intercept=v.rescale_intercept,
            entries=entries,
            variants=variants,
            header_crc32c=v.header_crc32c,
        )

    def fetch_payloads(self, volume_id: str, keys: Iterable[Sequence[int]],
                       timeout: Optional[float] = None, variant: str = "mean",
                       expect_header_crc32c: int = 0):
        """The raw ``BrickPayload`` stream, in the order of ``keys`` (errors left in place).
        ``expect_header_crc32c``: as in :meth:`fetch_bricks`."""
        req = pb.FetchBricksRequest(
            volume_id=volume_id,
            keys=[pb.BrickKey(level=k[0], x=k[1], y=k[2], z=k[3]) for k in keys],
            variant=VARIANTS.index(variant),
            expect_header_crc32c=expect_header_crc32c,
        )
        return self.stub.FetchBricks(req, timeout=timeout or self.timeout, metadata=self._md)

    def fetch_bricks(self, volume_id: str, keys: Iterable[Sequence[int]],
                     timeout: Optional[float] = None, variant: str = "mean",
                     expect_header_crc32c: int = 0) -> Iterator[Tuple[Key, int, bytes]]:
        """Yields ``(key, codec, stored_bytes)`` of pyramid ``variant`` in the order asked;
        raises :class:`BrickFetchError` at a brick the server could not read, ``grpc.RpcError``
        when the whole call fails (INVALID_ARGUMENT, NOT_FOUND, UNAUTHENTICATED, ...), and
        :class:`BrickStreamError` at a payload that is not the next key's, or at the end of a
        stream that ended (as if successfully) before every key had its payload.
        ``expect_header_crc32c``: non-zero, the ``header_crc32c`` of the ``Volume`` message the
        keys were chosen from (``get_volume_message``); if the store under ``volume_id`` has
        been replaced since, the call fails with FAILED_PRECONDITION and yields nothing."""
        asked = [tuple(int(c) for c in k) for k in keys]
        want_variant = VARIANTS.index(variant)
        n = 0
        for p in self.fetch_payloads(volume_id, asked, timeout, variant, expect_header_crc32c):
            key = (p.key.level, p.key.x, p.key.y, p.key.z)
            # One payload per key, in the order asked (the protocol's promise): a payload out
            # of place, of another key or pyramid (a server that ignores `variant` sends the
            # mean) would be taken for the brick asked for there.
            if (n >= len(asked) or p.ordinal != n or key != asked[n]
                    or p.variant != want_variant):
                got = VARIANTS[p.variant] if p.variant < len(VARIANTS) else f"variant {p.variant}"
                want = f"the {variant} brick {asked[n]}" if n < len(asked) else "no more"
                raise BrickStreamError(f"{volume_id}: FetchBricks payload {n} is the {got} brick "
                                       f"{key} (ordinal {p.ordinal}); {want} was asked for")
            n += 1
            if p.error_code:
                raise BrickFetchError(key, _CODE_BY_VALUE.get(p.error_code, grpc.StatusCode.UNKNOWN),
                                      p.error_message)
            yield key, int(p.codec), p.data
        if n != len(asked):
            raise BrickStreamError(f"{volume_id}: FetchBricks ended after {n} of "
                                   f"{len(asked)} payloads")

    def health(self, service: str = "") -> str:
        """The grpc.health.v1 status name ("SERVING", ...) of ``service`` ("" = the server)."""
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        stub = health_pb2_grpc.HealthStub(self.channel)
        resp = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=self.timeout)
        return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)


def decode(volume: VolumeInfo, key: Key, codec: int, data: bytes,
           variant: str = "mean") -> np.ndarray:
    """One fetched brick of pyramid ``variant`` as voxels [z, y, x] (apron included), read-only;
    constant bricks from the index."""
    s = volume.side
    e = volume.entries[volume.index(*key, variant=variant)]
    if int(e["flags"]) & CONSTANT:
        return constant_brick(e["value"], volume.dtype, s,
                              f"{volume.volume_id}: {variant} brick {tuple(key)}")
    # A crafted or damaged payload is a ValueError, never a buffer of the size its frame claims.
    data = decode_payload(codec, data, s**3 * volume.dtype.itemsize, f"{variant} brick {tuple(key)}")
    return np.frombuffer(data, dtype=volume.dtype).reshape(s, s, s)


def connect(addr: str, token: Optional[str] = None, tls_ca: Optional[str] = None,
            tls_server_name: Optional[str] = None, timeout: float = 30.0,
            tls_cert: Optional[str] = None, tls_key: Optional[str] = None) -> BrickStoreClient:
    """Opens a channel to ``addr`` ("host:port"). ``tls_ca``: a PEM file of the CA (or the
    self-signed certificate) to trust, which turns TLS on; ``token``: the bearer token sent as
    ``authorization`` metadata on every call; ``tls_cert``/``tls_key``: a client certificate
    for servers that require mutual TLS."""
    channel = open_channel(addr, MAX_MESSAGE_BYTES, tls_ca, tls_server_name, tls_cert, tls_key)
    return BrickStoreClient(channel, token=token, timeout=timeout)
