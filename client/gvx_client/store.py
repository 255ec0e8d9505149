"""Pure-Python reader of GVX brick stores (``.gvx``), written from ``docs/brick-format.md``.

It shares no code with the C++ reader, so tests use it as an independent check of what the
pre-filter wrote. Reads are by (level, x, y, z) and variant (``"mean"``, and for version-2
stores with extremes ``"max"`` and ``"min"``); ``level_array`` reassembles a whole level.
Compressed bricks need the optional ``zstandard`` / ``lz4`` packages (in requirements.txt and
the client's ``net`` extra). A ``Store`` may be read from several threads at once (positioned
reads of one file descriptor, and a read-only map of its index); ``close`` it last.
"""

from __future__ import annotations

import importlib
import json
import mmap
import os
import stat
import struct
from dataclasses import dataclass

import numpy as np

_HEADER = struct.Struct("<8s6I3II4Q16d4d2I2dI240sI")
VARIANTS = ("mean", "max", "min")  # index order of the variants (docs/brick-format.md)
_ENTRY = np.dtype(
    [
        ("offset", "<u8"),
        ("stored_bytes", "<u4"),
        ("codec", "u1"),
        ("flags", "u1"),
        ("reserved", "<u2"),
        ("min", "<f4"),
        ("max", "<f4"),
        ("value", "<f4"),
        ("crc32c", "<u4"),
    ]
)
# Stores and the wire are little-endian whatever the host (docs/brick-format.md).
_DTYPES = {1: np.dtype("u1"), 2: np.dtype("<i2"), 3: np.dtype("<u2"), 4: np.dtype("<f4")}
# What a reader accepts (docs/brick-format.md, "What a reader checks"): a crafted header must not
# make it loop, divide by zero or allocate what a (sparse) file claims.
MAX_LEVELS = 24
MAX_BRICKS_PER_VARIANT = 1 << 48
MAX_METADATA_BYTES = 16 << 20
MIN_BRICK_SIZE, MAX_BRICK_SIZE, MAX_APRON = 4, 256, 16
# Entries that verify=True checks at a time: its temporaries stay a few MiB whatever the index.
_VERIFY_CHUNK = 1 << 16


def brick_geometry_in_bounds(brick_size: int, apron: int) -> bool:
    """Whether an interior brick size and apron are ones a store may have (at most 288^3 voxels
    a brick): what every reader checks before sizing anything from them."""
    return MIN_BRICK_SIZE <= brick_size <= MAX_BRICK_SIZE and apron <= min(brick_size, MAX_APRON)
CONSTANT = 1
SUBTREE_CONSTANT = 2
CODEC_NAMES = {0: "none", 1: "lz4", 2: "zstd"}  # entry codec ids (docs/brick-format.md, 5)


def _crc32c_table():
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _crc32c_table()


def _crc32c_update(crc: int, data) -> int:
    """The CRC register after ``data``, from ``crc`` (no pre- or post-inversion)."""
    for b in data:
        crc = _TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc


try:  # Google's CRC-32C (C, with its own fallback): in requirements.txt and the "net" extra
    import google_crc32c as _google_crc32c
except ImportError:  # numpy alone: the byte loop, about 0.14 s per MiB
    _google_crc32c = None


def crc32c(data: bytes, crc: int = 0) -> int:
    """CRC-32C of ``data``, or of the bytes before it and then ``data`` where ``crc`` is theirs
    (so that a large buffer is checked in pieces): google-crc32c's where it is installed (a
    client checks a whole brick index with it; 16 MiB took over 2 s byte by byte), else the
    byte loop."""
    if _google_crc32c is not None:
        return _google_crc32c.extend(crc, bytes(data))
    return _crc32c_update(crc ^ 0xFFFFFFFF, data) ^ 0xFFFFFFFF


@dataclass
class Level:
    dims: tuple
    bricks: tuple
    first: int


def level_position(levels, level: int, x: int, y: int, z: int, what: str) -> int:
    """Position of brick (level, x, y, z) within one variant's entries (``levels``' ``first``
    plus z, y, x order), or KeyError starting with ``what`` for a key outside the pyramid: an x
    past its level's row would be another brick's entry, and a negative level Python's last."""
    if not 0 <= level < len(levels):
        raise KeyError(f"{what}: no level {level} (the pyramid has {len(levels)})")
    lv = levels[level]
    if not all(0 <= c < n for c, n in zip((x, y, z), lv.bricks)):
        raise KeyError(f"{what}: no brick {(level, x, y, z)} (level {level} has "
                       f"{lv.bricks[0]}x{lv.bricks[1]}x{lv.bricks[2]} bricks)")
    return lv.first + (z * lv.bricks[1] + y) * lv.bricks[0] + x


def _pyramid(dims, brick_size, path):
    """The levels for level-0 ``dims`` and brick size N, or ValueError when they are not a
    pyramid of at most MAX_LEVELS levels and MAX_BRICKS_PER_VARIANT bricks."""
    levels = []
    d = list(dims)
    first = 0
    while True:
        if len(levels) == MAX_LEVELS:
            raise ValueError(f"{path}: pyramid geometry needs more than {MAX_LEVELS} levels")
        b = [-(-x // brick_size) for x in d]
        levels.append(Level(tuple(d), tuple(b), first))
        first += b[0] * b[1] * b[2]
        if first > MAX_BRICKS_PER_VARIANT:
            raise ValueError(f"{path}: pyramid geometry has too many bricks")
        if b == [1, 1, 1]:
            return levels, first
        d = [(x + 1) // 2 for x in d]



def is_voxel_value(value: float, dtype: np.dtype) -> bool:
    """Whether every voxel of ``dtype`` can equal a constant entry's ``value``: finite, and for
    an integer dtype a whole number within its range (numpy's cast of anything else is
    platform-dependent garbage: NaN to uint16 gave 0, 1e9 gave 51712 in the C++ reader)."""
    v = float(value)
    if not np.isfinite(v):
        return False
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return info.min <= v <= info.max and v == int(v)
    return True


def constant_brick(value: float, dtype: np.dtype, side: int, what: str) -> np.ndarray:
    """A constant brick of ``side``^3 voxels, read-only as a decoded payload's is (a view of the
    bytes read), or ValueError starting with ``what`` when ``value`` is not a voxel value of
    ``dtype``."""
    if not is_voxel_value(value, dtype):
        raise ValueError(f"{what} is constant with value {float(value)!r}, which is not a "
                         f"{np.dtype(dtype).name} value")
    brick = np.full((side, side, side), value, dtype=dtype)
    brick.flags.writeable = False
    return brick


def decode_payload(codec: int, data: bytes, expected: int, what: str) -> bytes:
    """A stored payload (codec 0 none, 1 lz4, 2 zstd) decoded to exactly ``expected`` bytes, one
    brick; anything else is a ValueError that starts with ``what``."""
    try:
        package = {1: "lz4", 2: "zstandard"}.get(codec)
        if package:
            try:
                importlib.import_module("lz4.block" if codec == 1 else package)
            except ImportError as exc:
                raise ImportError(f"{what} is {CODEC_NAMES[codec]}-compressed: reading it needs "
                                  f"the {package} package (pip install {package})") from exc
        if codec == 1:
            import lz4.block

            data = lz4.block.decompress(data, uncompressed_size=expected)
        elif codec == 2:
            import zstandard

            # A frame that declares its size is decoded into a buffer of that size, whatever
            # max_output_size says: refuse any other size before allocating it.
            size = zstandard.frame_content_size(data)
            if size not in (-1, expected):
                raise ValueError(f"zstd frame declares {size} bytes")
            # One frame (docs/brick-format.md, section 5) and nothing after it: python-zstandard
            # stops after the first frame and ignored what followed, where ZSTD_decompress in
            # the C++ reader refuses junk there or a second frame past the brick's size.
            data = zstandard.ZstdDecompressor().decompress(data, max_output_size=expected,
                                                           allow_extra_data=False)
        elif codec != 0:
            raise ValueError(f"unknown codec {codec}")
    except ImportError:
        raise
    except Exception as exc:  # the codecs' own errors (LZ4BlockError, ZstdError)
        raise ValueError(f"{what}: payload is corrupt ({exc})") from exc
    if len(data) != expected:
        raise ValueError(f"{what} decodes to {len(data)} bytes, not {expected}")
    return data

class Store:
    """An open ``.gvx`` store, read through the file it opened until ``close()`` (or the end
    of a ``with`` block): a store replaced under its name meanwhile, as the writer replaces one
    (a new file renamed onto the name), is not mixed in. Opening always checks the header's
    geometry and that the index and metadata lie inside the file (a damaged or crafted store is
    a ValueError, never a hang or an unbounded allocation). ``verify=True`` also checks the
    header, index and metadata CRCs and every entry's codec, flags, range, payload extent and
    size and constant value on open, and each brick's CRC when it is read (slow in Python).
    Reading a brick checks its own entry's codec, extent and size first, with or without
    ``verify``, so that it reads at most one brick's bytes. A brick that does not decode to
    exactly one brick, or a constant one whose value is not of the dtype, is a ValueError.

    ``entries`` is a read-only map of the file's brick index (32 bytes a brick; gigabytes for a
    large volume at brick size 4), not a copy: opening reads the header and the metadata, and
    the index's pages are read as they are used. ``verify=True`` scans it in pieces. Without
    ``verify``, a max or min level-0 entry is compared with the mean's (its copy) when it is
    looked up through ``entry`` or ``brick``, rather than all of them on open. The store is
    replaced by renaming, never rewritten in place, by the writer: a file truncated in place
    under an open Store makes a later look-up past the new end a SIGBUS, as with any map."""

    def __init__(self, path: str, verify: bool = False):
        self.path = path
        self.verify = verify
        self._fd = None  # (for __del__ when the open fails)
        self._map = None
        self.entries = None
        # Held open until close(): the writer replaces a store by renaming a new file onto its
        # name, and bricks read by name again would be the new file's under the old index.
        # O_NONBLOCK: opening a FIFO for reading would wait for a writer (no effect on files).
        self._fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0)
                           | getattr(os, "O_NONBLOCK", 0))
        try:
            st = os.fstat(self._fd)
            if not stat.S_ISREG(st.st_mode):
                raise ValueError(f"{path}: not a regular file")
            self._open(st.st_size)
        except BaseException:
            self.close()
            raise

    def _read(self, offset: int, n: int) -> bytes:
        """Up to ``n`` bytes at ``offset`` of the file opened (short at its end)."""
        if self._fd is None:
            raise ValueError(f"{self.path}: the store is closed")
        parts = []
        while n > 0:  # pread may return less than asked for (large reads, signals)
            b = os.pread(self._fd, n, offset)
            if not b:
                break
            parts.append(b)
            offset += len(b)
            n -= len(b)
        return b"".join(parts)

    def close(self) -> None:
        """Closes the file and unmaps the index (``entries`` is None afterwards); reading a
        brick afterwards is a ValueError. Idempotent. Arrays taken from ``entries`` (slices,
        rows) keep the map until they are gone; copies do not."""
        fd, self._fd = self._fd, None
        m, self._map = self._map, None
        self.entries = None
        if m is not None:
            try:
                m.close()
            except BufferError:  # a caller's view of entries: the map goes with the last one
                pass
        if fd is not None:
            os.close(fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __getstate__(self):
        # The descriptor number would name another file, or none, in another process.
        raise TypeError(f"{self.path}: a Store holds an open file and cannot be pickled; open "
                        "the store again in the other process")

    def __del__(self):
        try:
            self.close()
        except Exception:  # at interpreter exit os may be gone already
            pass

    def _open(self, file_bytes: int) -> None:
        path, verify = self.path, self.verify
        raw = self._read(0, 512)
        if len(raw) < 512:
            raise ValueError(f"{path}: shorter than a GVX header")
        fields = _HEADER.unpack(raw)
        if fields[0] != b"GVXBRICK":
            raise ValueError(f"{path}: not a GVX store")
        (self.version, header_bytes, dtype, self.brick_size, self.apron,
         self.num_levels) = fields[1:7]
        self.dims = tuple(fields[7:10])
        self.alignment = fields[10]
        self.index_offset, self.index_count, self.meta_offset, self.meta_bytes = fields[11:15]
        self.patient_matrix = np.array(fields[15:31], dtype=np.float64).reshape(4, 4)
        self.value_min, self.value_max, self.window_center, self.window_width = fields[31:35]
        self.rescale_slope = fields[37] or 1.0
        self.rescale_intercept = fields[38]
        if self.version not in (1, 2):
            raise ValueError(f"{path}: unsupported store version {self.version}")
        # Version 1 has the mean pyramid only (the field's bytes are reserved zero there).
        self.variants = 1 if self.version == 1 else fields[39]
        if self.variants not in (1, 3):
            raise ValueError(f"{path}: invalid variant count {self.variants}")
        if verify and crc32c(raw[:508]) != fields[-1]:
            raise ValueError(f"{path}: header checksum mismatch")
        if dtype not in _DTYPES:
            raise ValueError(f"{path}: invalid dtype {dtype} in header")
        self.dtype = np.dtype(_DTYPES[dtype])
        a = self.alignment
        if (header_bytes != 512 or not brick_geometry_in_bounds(self.brick_size, self.apron)
                or not 8 <= a <= 1 << 30 or a & (a - 1)
                or 0 in self.dims):
            raise ValueError(f"{path}: invalid brick geometry or layout in header")
        # The geometry before anything is sized from the header.
        values = (self.value_min, self.value_max, self.window_center, self.window_width,
                  self.rescale_slope, self.rescale_intercept)
        if not all(np.isfinite(values)) or not self.value_min <= self.value_max:
            raise ValueError(f"{path}: non-finite or reversed value range, window or rescale "
                             "in header")
        self.levels, first = _pyramid(self.dims, self.brick_size, path)
        self.bricks_per_variant = first
        if len(self.levels) != self.num_levels or first * self.variants != self.index_count:
            raise ValueError(f"{path}: pyramid geometry disagrees with the header")
        index_bytes = self.index_count * 32
        if (self.index_offset > file_bytes or index_bytes > file_bytes - self.index_offset
                or self.meta_offset > file_bytes
                or self.meta_bytes > file_bytes - self.meta_offset):
            raise ValueError(f"{path}: truncated store (index or metadata past end of file)")
        if self.meta_bytes > MAX_METADATA_BYTES:
            raise ValueError(f"{path}: metadata of {self.meta_bytes} bytes is over the limit")
        meta = self._read(self.meta_offset, self.meta_bytes)
        if len(meta) != self.meta_bytes:
            raise ValueError(f"{path}: truncated store (index or metadata past end of file)")
        # The index is mapped, not read: at brick size 4 it is gigabytes. The map is of the
        # descriptor opened (the file, not the name), from the page its offset lies in.
        start = self.index_offset - self.index_offset % mmap.ALLOCATIONGRANULARITY
        self._map = mmap.mmap(self._fd, self.index_offset + index_bytes - start,
                              access=mmap.ACCESS_READ, offset=start)
        self.entries = np.frombuffer(self._map, dtype=_ENTRY, count=self.index_count,
                                     offset=self.index_offset - start)
        if verify:
            index_crc, meta_crc = fields[35:37]
            raw_index = self.entries.view(np.uint8)
            crc, step = 0, _VERIFY_CHUNK * _ENTRY.itemsize
            for lo in range(0, index_bytes, step):
                crc = crc32c(raw_index[lo : lo + step], crc)
            if crc != index_crc:
                raise ValueError(f"{path}: brick index checksum mismatch")
            if crc32c(meta) != meta_crc:
                raise ValueError(f"{path}: metadata checksum mismatch")
        try:
            self.meta = json.loads(meta.decode("utf-8"))
        except (ValueError, RecursionError) as e:  # bad UTF-8 or JSON, or nested too deep
            raise ValueError(f"{path}: metadata is not valid JSON") from e
        if verify:
            for lo in range(0, self.index_count, _VERIFY_CHUNK):
                self._verify_entries(lo, self.entries[lo : lo + _VERIFY_CHUNK])
            n0 = int(np.prod(self.levels[0].bricks))
            for v in range(1, self.variants):
                for lo in range(0, n0, _VERIFY_CHUNK):
                    hi = min(lo + _VERIFY_CHUNK, n0)
                    copy = self.entries[v * first + lo : v * first + hi].view(np.uint8)
                    if not np.array_equal(copy, self.entries[lo:hi].view(np.uint8)):
                        raise ValueError(f"{path}: level-0 entries of variant {VARIANTS[v]} "
                                         "differ")

    def _verify_entries(self, lo: int, entries: np.ndarray) -> None:
        """verify=True's rules of docs/brick-format.md, section 4, for ``entries``, index
        entries ``lo`` on."""
        path = self.path
        flags = entries["flags"]
        stored = (flags & CONSTANT) == 0
        if np.any(entries["codec"] > 2):
            raise ValueError(f"{path}: an entry has an unknown codec")
        if np.any(flags & ~np.uint8(CONSTANT | SUBTREE_CONSTANT)):
            raise ValueError(f"{path}: an entry has unknown flag bits")
        # A constant entry as the writer writes it: no payload, a value of the dtype.
        const = entries[~stored]
        if np.any(const["offset"] != 0) or np.any(const["stored_bytes"] != 0) or \
                np.any(const["crc32c"] != 0) or np.any(const["codec"] != 0):
            raise ValueError(f"{path}: a constant entry has a payload offset, size, CRC "
                             "or codec")
        values = const["value"].astype(np.float64)
        bad = ~np.isfinite(values)
        if np.issubdtype(self.dtype, np.integer):
            info = np.iinfo(self.dtype)
            with np.errstate(invalid="ignore"):
                bad |= (values < info.min) | (values > info.max) | (values != np.trunc(values))
        if np.any(bad):
            raise ValueError(f"{path}: a constant entry has value {float(values[bad][0])!r}, "
                             f"which is not a {self.dtype.name} value")
        vmin, vmax = entries["min"], entries["max"]
        with np.errstate(invalid="ignore"):
            bad = ~(np.isfinite(vmin) & np.isfinite(vmax) & (vmin <= vmax))
        if np.any(bad):
            raise ValueError(f"{path}: an entry has range [{vmin[bad][0]}, {vmax[bad][0]}], not "
                             "finite with min <= max")
        sub = (flags & SUBTREE_CONSTANT) != 0
        if np.any(sub & (stored | (vmin != vmax))):
            raise ValueError(f"{path}: an entry is marked subtree-constant but is not constant "
                             "with min == max")
        if np.any((const["value"] < const["min"]) | (const["value"] > const["max"])):
            raise ValueError(f"{path}: a constant entry has a value outside its range")
        # Compared without overflow: offset + stored_bytes wraps in uint64.
        offset, size = entries["offset"], entries["stored_bytes"].astype(np.uint64)
        end = np.uint64(self.index_offset)
        if np.any(stored & ((offset > end) | (size > end - np.minimum(offset, end)))):
            raise ValueError(f"{path}: an entry points past the payload area")
        codec = entries["codec"]
        impossible = stored & np.where(codec == 0, size != self.brick_bytes,
                                       size >= self.brick_bytes)
        if np.any(impossible):
            i = lo + int(np.flatnonzero(impossible)[0])
            variant, *key = self.key_of(i)
            raise ValueError(f"{path}: {variant} brick {tuple(key)} "
                             f"{self._payload_problem(self.entries[i])} (corrupt store)")

    @property
    def side(self) -> int:
        return self.brick_size + 2 * self.apron

    @property
    def brick_bytes(self) -> int:
        """Bytes of one decoded brick: side^3 voxels of the dtype, apron included."""
        return self.side**3 * self.dtype.itemsize

    def key_of(self, i: int) -> tuple:
        """(variant, level, x, y, z) of index entry ``i`` (the inverse of ``index``)."""
        v, p = divmod(int(i), self.bricks_per_variant)
        level = max(l for l, lv in enumerate(self.levels) if lv.first <= p)
        lv = self.levels[level]
        yz, x = divmod(p - lv.first, lv.bricks[0])
        z, y = divmod(yz, lv.bricks[1])
        return VARIANTS[v], level, x, y, z

    def _payload_problem(self, e):
        """Why stored entry ``e`` cannot hold one brick, or None (docs/brick-format.md,
        section 4): an unknown codec, a payload reaching past the payload area, or a size no
        brick has in its codec. Checked before anything is read for it, so that a crafted
        entry costs at most one brick's bytes."""
        codec, offset, n = int(e["codec"]), int(e["offset"]), int(e["stored_bytes"])
        if codec not in CODEC_NAMES:
            return f"has unknown codec {codec}"
        if offset > self.index_offset or n > self.index_offset - offset:
            return "points past the payload area"
        if n != self.brick_bytes if codec == 0 else n >= self.brick_bytes:
            return (f"stores {n} bytes as {CODEC_NAMES[codec]}, impossible for a brick of "
                    f"{self.brick_bytes} bytes")
        return None

    @property
    def variant_names(self) -> tuple:
        return VARIANTS[: self.variants]

    def index(self, level: int, x: int, y: int, z: int, variant: str = "mean") -> int:
        """Position of the brick's entry in the (variant-major) index."""
        if variant not in self.variant_names:
            raise KeyError(f"{self.path}: no {variant} pyramid in this store")
        v = VARIANTS.index(variant)
        return v * self.bricks_per_variant + level_position(self.levels, level, x, y, z, self.path)

    def entry(self, level, x, y, z, variant="mean"):
        """The brick's index entry (a record of ``entries``). A level-0 entry of the max or min
        pyramid is checked against the mean's, of which it is a copy (docs/brick-format.md,
        section 3): ``verify=True`` checks them all on open, and opening without it reads no
        entry."""
        if self._fd is None:
            raise ValueError(f"{self.path}: the store is closed")
        i = self.index(level, x, y, z, variant)
        e = self.entries[i]
        if level == 0 and variant != "mean":
            mean = self.entries[i - VARIANTS.index(variant) * self.bricks_per_variant]
            if e.tobytes() != mean.tobytes():
                raise ValueError(f"{self.path}: level-0 entries of variant {variant} differ "
                                 f"(brick {(level, x, y, z)})")
        return e

    def brick(self, level: int, x: int, y: int, z: int, variant: str = "mean") -> np.ndarray:
        """The decoded brick as an array indexed [k, j, i] (z, y, x), apron included.
        Read-only, stored or constant alike (``.copy()`` it to write into it)."""
        e = self.entry(level, x, y, z, variant)
        s = self.side
        what = f"{self.path}: {variant} brick {(level, x, y, z)}"
        if e["flags"] & CONSTANT:
            return constant_brick(e["value"], self.dtype, s, what)
        why = self._payload_problem(e)
        if why:
            raise ValueError(f"{what} {why} (corrupt store)")
        data = self._read(int(e["offset"]), int(e["stored_bytes"]))
        if len(data) != int(e["stored_bytes"]):
            raise ValueError(f"{what} is past the end of the file (truncated store?)")
        if self.verify and crc32c(data) != int(e["crc32c"]):
            raise ValueError(f"{what} checksum mismatch")
        data = decode_payload(int(e["codec"]), data, self.brick_bytes, what)
        return np.frombuffer(data, dtype=self.dtype).reshape(s, s, s)

    def level_array(self, level: int, variant: str = "mean") -> np.ndarray:
        """The whole level of one pyramid as an array [z, y, x] of the store's dtype."""
        if not 0 <= level < len(self.levels):
            raise KeyError(f"{self.path}: no level {level} (the pyramid has {len(self.levels)})")
        lv = self.levels[level]
        n, a = self.brick_size, self.apron
        out = np.empty(lv.dims[::-1], dtype=self.dtype)
        for bz in range(lv.bricks[2]):
            for by in range(lv.bricks[1]):
                for bx in range(lv.bricks[0]):
                    b = self.brick(level, bx, by, bz, variant)
                    z0, y0, x0 = bz * n, by * n, bx * n
                    z1 = min(z0 + n, lv.dims[2])
                    y1 = min(y0 + n, lv.dims[1])
                    x1 = min(x0 + n, lv.dims[0])
                    out[z0:z1, y0:y1, x0:x1] = b[a : a + z1 - z0, a : a + y1 - y0, a : a + x1 - x0]
        return out


def reduce2(a: np.ndarray) -> np.ndarray:
    """One 2x2x2 mean level, as the format specifies: the mean of the existing voxels 2v, 2v+1
    on each axis, rounded half away from zero for integer types. ``a`` is [z, y, x]."""
    acc = a.astype(np.float64)
    for axis in range(3):
        n = acc.shape[axis]
        even = np.take(acc, np.arange(0, n, 2), axis=axis)
        odd_idx = np.arange(1, n, 2)
        odd = np.take(acc, odd_idx, axis=axis)
        count_shape = [1, 1, 1]
        count_shape[axis] = even.shape[axis]
        counts = np.ones(count_shape)
        pad = [(0, 0)] * 3
        pad[axis] = (0, even.shape[axis] - odd.shape[axis])
        odd_full = np.pad(odd, pad)
        c = np.ones(even.shape[axis])
        c[: odd.shape[axis]] = 2
        counts = c.reshape(count_shape)
        acc = (even + odd_full) / counts
    if np.issubdtype(a.dtype, np.integer):
        acc = np.sign(acc) * np.floor(np.abs(acc) + 0.5)
    return acc.astype(a.dtype)


def pool2(a: np.ndarray, op) -> np.ndarray:
    """One 2x2x2 level of the max (``op=np.maximum``) or min (``np.minimum``) pyramid: the
    extreme of the existing voxels 2v, 2v+1 on each axis (an odd axis's last voxel alone).
    ``a`` is [z, y, x]."""
    out = a
    for axis in range(3):
        n = out.shape[axis]
        even = np.take(out, np.arange(0, n, 2), axis=axis)
        # Where 2v+1 is past the edge, pair the last voxel with itself: the extreme is unchanged.
        odd = np.take(out, np.minimum(np.arange(1, n + 1, 2), n - 1), axis=axis)
        out = op(even, odd)
    return out
