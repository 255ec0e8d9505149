"""Client of the GVX render node (``gvx.render.v1``): list volumes, open a session, set the
view, iterate frames (decoded to numpy RGBA with Pillow), render one image. No VTK.

>>> rc = connect("127.0.0.1:50052")                           # doctest: +SKIP
>>> s = rc.open_session(rc.list_volumes()[0].volume_id)       # doctest: +SKIP
>>> s.set_view(size=(256, 256), view="left", mode="mip")      # doctest: +SKIP
>>> for f in s.frames(timeout=30):                             # doctest: +SKIP
...     if f.converged:
...         break
>>> rgba, depth = rc.render_image("ct", size=(512, 512), depth=True)  # doctest: +SKIP
>>> mip, _ = rc.render_image("ct", mode="mip", pixel_format="gray16")   # doctest: +SKIP

Views are described with the options of ``gvx-snap`` (``make_view``): named views and presets
travel by name and the node resolves them with the render core's own functions, so
``python -m gvx_client snap`` and ``gvx-snap`` render the same image. Window, level and iso
values are in modality units (HU for CT), as in gvx-snap.

A ``RenderClient`` is thread-safe (one channel). A ``Session`` belongs to one thread, except
``set_view``, which may be called from any thread while another iterates ``frames``.
"""

from __future__ import annotations

import io
import math
import numbers
import queue
import threading
from dataclasses import dataclass
from typing import Iterator, Optional, Sequence, Tuple

import grpc
import numpy as np

from gvx_client._channel import GrpcClient, open_channel
from gvx_client._proto import brickstore_pb2 as bpb
from gvx_client._proto import render_pb2 as pb
from gvx_client._proto import render_pb2_grpc as pb_grpc

MAX_MESSAGE_BYTES = 256 << 20
VIEWS = ("anterior", "posterior", "left", "right", "superior", "inferior")
MODES = {"dvr": pb.RENDER_MODE_DVR, "mip": pb.RENDER_MODE_MIP, "minip": pb.RENDER_MODE_MINIP,
         "iso": pb.RENDER_MODE_ISO, "slice": pb.RENDER_MODE_SLICE}
SLAB_MODES = {"mip": pb.RENDER_MODE_MIP, "minip": pb.RENDER_MODE_MINIP, "avg": pb.RENDER_MODE_DVR}
QUALITIES = {None: pb.QUALITY_UNSPECIFIED, "auto": pb.QUALITY_UNSPECIFIED,
             "interactive": pb.QUALITY_INTERACTIVE, "full": pb.QUALITY_FULL}
ENCODINGS = {None: pb.IMAGE_ENCODING_UNSPECIFIED, "jpeg": pb.IMAGE_ENCODING_JPEG,
             "png": pb.IMAGE_ENCODING_PNG, "raw": pb.IMAGE_ENCODING_RAW}
# RenderImage's pixel formats by name. "gray16" and "float32" are the values of MIP, MinIP and
# slice views in stored units (see Frame.value and render.proto's PixelFormat).
PIXEL_FORMATS = {None: pb.PIXEL_FORMAT_RGBA8, "rgba8": pb.PIXEL_FORMAT_RGBA8,
                 "gray8": pb.PIXEL_FORMAT_GRAY8, "gray16": pb.PIXEL_FORMAT_GRAY16,
                 "float32": pb.PIXEL_FORMAT_GRAY_FLOAT32,
                 "rgba_float32": pb.PIXEL_FORMAT_RGBA_FLOAT32}
VALUE_FORMATS = (pb.PIXEL_FORMAT_GRAY16, pb.PIXEL_FORMAT_GRAY_FLOAT32)


def _name(table, value, what):
    # (make_view(delivery="fast") raised a KeyError that named the value alone.)
    if value not in table:
        raise ValueError(f"unknown {what} {value!r} (known: {', '.join(k for k in table if k)})")
    return table[value]


def _enum(table, value, what):
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    return _name(table, value, what)


def _numbers(values: Sequence[float], n: int, what: str, meaning: str):
    v = [float(x) for x in values]
    if len(v) != n:
        raise ValueError(f"{what} wants {n} numbers: {meaning}")
    return v


def _image_size(size) -> Tuple[int, int]:
    # The node reads a width or height of 0 as its default, 512: (0, 32), or (0.5, 0.5) cut to
    # (0, 0), came back 512 wide; a string such as "64x64" was read as (6, 4).
    try:
        w, h = size
    except (TypeError, ValueError):
        w = h = None
    for v in (w, h):
        if (isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v)
                or v != int(v) or v < 1):
            raise ValueError(f"size wants (width, height), two whole numbers >= 1, not {size!r}")
    return int(w), int(h)


def _set_vec(msg: "pb.Vec3", xyz: Sequence[float]) -> None:
    msg.x, msg.y, msg.z = xyz


def make_view(size: Tuple[int, int] = (512, 512), view: Optional[str] = "anterior",
              camera: Optional[Sequence[float]] = None, ortho: bool = False, fov: float = 30.0,
              ortho_height: Optional[float] = None,
              mode: str = "dvr", preset: Optional[str] = None, window: Optional[float] = None,
              level: Optional[float] = None, iso: float = 300.0, slab: float = 0.0,
              slab_mode: str = "mip", quality: Optional[float] = None, depth: bool = False,
              shading: bool = True, delivery: Optional[str] = None,
              encoding: Optional[str] = None, jpeg_quality: int = 0,
              clip_box: Optional[Sequence[float]] = None,
              clip_plane: Optional[Sequence[float]] = None,
              near: Optional[float] = None, far: Optional[float] = None,
              sequence: int = 0) -> "pb.ViewUpdate":
    """A ``ViewUpdate`` from gvx-snap's options. ``size``: (width, height) in pixels, whole
    numbers >= 1 (else ``ValueError``). ``camera``: 9 numbers eye, center, up (LPS mm);
    otherwise the named ``view``. ``ortho_height``: the orthographic view's height in mm
    (implies ``ortho``; None: fitted to the volume). ``quality`` is gvx-snap's LOD factor;
    ``delivery`` the stream's quality mode (None/"auto", "interactive", "full").
    ``clip_box``: 6 numbers, two opposite corners (LPS mm) of the box to keep; ``clip_plane``:
    4 numbers nx, ny, nz, offset keeping the half-space nx*x + ny*y + nz*z >= offset (mm).
    ``near``, ``far``: distances (mm) in front of the eye between which the view is drawn."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}")
    width, height = _image_size(size)
    u = pb.ViewUpdate(sequence=sequence, width=width, height=height, mode=MODES[mode],
                      iso_value=float(iso), want_depth=bool(depth), modality_units=True,
                      no_shading=not shading, quality=_name(QUALITIES, delivery, "delivery"),
                      encoding=_name(ENCODINGS, encoding, "encoding"),
                      jpeg_quality=int(jpeg_quality))
    if camera is not None:
        c = _numbers(camera, 9, "camera", "eye, center, up")
        _set_vec(u.camera.eye, c[0:3])
        _set_vec(u.camera.center, c[3:6])
        _set_vec(u.camera.up, c[6:9])
    else:
        u.named_view = view or "anterior"
    if ortho_height is not None:
        ortho = True
        u.camera.ortho_height_mm = float(ortho_height)
    if near is not None:
        u.camera.near_mm = float(near)
    if far is not None:
        u.camera.far_mm = float(far)
    if camera is not None or ortho or fov != 30.0 or near is not None or far is not None:
        # A camera message chooses the projection: fov 0 would mean orthographic.
        u.camera.fov_y_deg = 0.0 if ortho else float(fov)
    if preset:
        u.transfer_function.preset = preset
    if window is not None or level is not None:
        if window is None or window <= 0:
            raise ValueError("level needs window > 0")
        u.window.width = float(window)
        u.window.center = float(level or 0.0)
    if slab or slab_mode != "mip":
        u.slice.slab_thickness_mm = float(slab)
        u.slice.slab_mode = _name(SLAB_MODES, slab_mode, "slab_mode")
    if quality is not None:
        u.lod_quality = float(quality)
    if clip_box is not None:
        b = _numbers(clip_box, 6, "clip_box", "two corners x, y, z (mm)")
        _set_vec(u.clip_box.min, b[0:3])
        _set_vec(u.clip_box.max, b[3:6])
    if clip_plane is not None:
        c = _numbers(clip_plane, 4, "clip_plane", "nx, ny, nz, offset (mm)")
        cp = u.clip_planes.add()
        _set_vec(cp.normal, c[0:3])
        cp.offset_mm = c[3]
    return u


def clip_box_extent(info: "pb.OpenSessionResponse", box: Sequence[float]):
    """What a clip box keeps of a session's volume, as the render core computes it
    (``gvx::SetPatientClipBox``): the voxel-axis box around the 8 corners of ``box`` (6 numbers,
    two opposite corners in patient LPS mm, in either order), as fractions of the volume's voxel
    box, cut to it. Returns ``(lo, hi)``, 3 floats each (x, y, z voxel axes); the box keeps
    nothing where ``not hi[k] > lo[k]`` on some axis (flat along it, or outside the volume)."""
    b = _numbers(box, 6, "clip_box", "two corners x, y, z (mm)")
    m = np.asarray(info.patient_matrix, dtype=np.float64).reshape(4, 4)
    inv = np.linalg.inv(m[:3, :3])
    corners = np.array([[b[3] if c & 1 else b[0], b[4] if c & 2 else b[1],
                         b[5] if c & 4 else b[2]] for c in range(8)])
    idx = (corners - m[:3, 3]) @ inv.T  # voxel indices, voxel i's centre at i
    f = (idx + 0.5) / np.asarray(info.volume.dims, dtype=np.float64)
    return np.maximum(0.0, f.min(axis=0)), np.minimum(1.0, f.max(axis=0))


@dataclass
class Frame:
    """One received frame: ``rgba`` is (height, width, 4) uint8 (JPEG frames: alpha 255; None
    for the value formats), ``depth`` (height, width) float32 mm or None; ``value`` (height,
    width) for GRAY16 (uint16) and GRAY_FLOAT32 (float32, NaN where nothing was hit) frames,
    else None; ``message`` the raw ``Frame``."""

    number: int
    sequence: int
    converged: bool
    rgba: np.ndarray
    depth: Optional[np.ndarray]
    stats: "pb.FrameStats"
    encoding: int
    nbytes: int
    view_size: Tuple[int, int]
    message: "pb.Frame"
    value: Optional[np.ndarray] = None
    # RenderImage only: what the store's reader assumed where the scan did not say ("no
    # PixelSpacing: 1 mm pixels assumed"); a session has them in ``Session.info.notes``.
    notes: Tuple[str, ...] = ()

    def stored(self) -> np.ndarray:
        """The value image in stored units (float64), NaN where the ray hit nothing (GRAY16:
        known only with ``depth=True``; without it a miss reads as the mapping of pixel 0)."""
        if self.value is None:
            raise ValueError("not a GRAY16/GRAY_FLOAT32 frame")
        m = self.message
        v = self.value.astype(np.float64) * (m.value_slope or 1.0) + m.value_intercept
        if self.depth is not None:
            v[~np.isfinite(self.depth)] = np.nan
        return v

    def modality(self) -> np.ndarray:
        """The value image in modality units (HU for CT): ``stored() * rescale_slope +
        rescale_intercept``."""
        m = self.message
        return self.stored() * (m.rescale_slope or 1.0) + m.rescale_intercept


class FrameError(ValueError):
    """A frame that does not hold what its header says (a misbehaving node): an image or depth
    that is not ``width`` x ``height`` pixels of its format, or an image that does not decode."""


def _raw(f: "pb.Frame", data: bytes, dtype: str, shape: tuple, what: str) -> np.ndarray:
    want = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if len(data) != want:
        per = f"{shape[2]} {np.dtype(dtype).name}" if len(shape) == 3 else np.dtype(dtype).name
        raise FrameError(f"frame {f.frame_number}: its {what} holds {len(data)} bytes, not the "
                         f"{want} of {f.width}x{f.height} pixels of {per}")
    return np.frombuffer(data, dtype).reshape(shape)


def _decoded(f: "pb.Frame", rgba: bool) -> np.ndarray:
    from PIL import Image

    try:
        im = Image.open(io.BytesIO(f.image))
        a = np.asarray(im.convert("RGBA") if rgba else im)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise FrameError(f"frame {f.frame_number}: its image does not decode: {e}") from None
    want = (f.height, f.width, 4) if rgba else (f.height, f.width)
    if a.shape != want:
        got = f"{a.shape[1]}x{a.shape[0]} pixels" if a.ndim >= 2 else f"{a.shape}"
        if a.ndim == 3 and not rgba:
            got += f" of {a.shape[2]} channels"
        raise FrameError(f"frame {f.frame_number}: its image decodes to {got}, not "
                         f"{f.width}x{f.height}{'' if rgba else ' of one channel'}")
    return a


def decode_frame(f: "pb.Frame") -> Frame:
    """Decodes a ``Frame`` message (JPEG/PNG with Pillow, RAW by its pixel format). Raises
    ``FrameError`` when the image or the depth is not ``width`` x ``height`` pixels (a PNG
    of another size, bytes of the wrong length) or the image does not decode."""
    w, h = f.width, f.height
    value = None
    rgba = None
    if f.pixel_format == pb.PIXEL_FORMAT_GRAY16:
        if f.encoding == pb.IMAGE_ENCODING_PNG:
            value = _decoded(f, rgba=False).astype(np.uint16)
        else:
            value = _raw(f, f.image, "<u2", (h, w), "image")
    elif f.pixel_format == pb.PIXEL_FORMAT_GRAY_FLOAT32:
        value = _raw(f, f.image, "<f4", (h, w), "image")
    elif f.encoding in (pb.IMAGE_ENCODING_JPEG, pb.IMAGE_ENCODING_PNG):
        rgba = _decoded(f, rgba=True)
    elif f.pixel_format in (pb.PIXEL_FORMAT_RGBA8, pb.PIXEL_FORMAT_UNSPECIFIED):
        rgba = _raw(f, f.image, np.uint8, (h, w, 4), "image")
    elif f.pixel_format == pb.PIXEL_FORMAT_GRAY8:
        g = _raw(f, f.image, np.uint8, (h, w), "image")
        rgba = np.dstack([g, g, g, np.full_like(g, 255)])
    elif f.pixel_format == pb.PIXEL_FORMAT_RGBA_FLOAT32:
        rgba = _raw(f, f.image, "<f4", (h, w, 4), "image")
    else:
        raise FrameError(f"unsupported pixel format {f.pixel_format}")
    depth = _raw(f, f.depth, "<f4", (h, w), "depth") if f.depth else None
    return Frame(number=f.frame_number, sequence=f.sequence, converged=f.converged, rgba=rgba,
                 depth=depth, stats=f.stats, encoding=f.encoding, nbytes=len(f.image) + len(f.depth),
                 view_size=(f.view_width or w, f.view_height or h), message=f, value=value)


_END = object()


class StreamError(grpc.RpcError):
    """The status a node ended an Interact stream with, from its last frame (``Frame.error_code``,
    ``error_message``); as a ``grpc.RpcError``, with ``code()`` and ``details()``."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self._code = next((c for c in grpc.StatusCode if c.value[0] == code), grpc.StatusCode.UNKNOWN)
        self._message = message

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._message

    def __str__(self) -> str:
        return f"{self._code.name}: {self._message}"


class Session:
    """An open session. ``set_view`` sends a view (the first call opens the Interact stream);
    ``frames`` yields decoded frames; ``end_stream`` half-closes (the node finishes the current
    view, then ends the stream); ``close`` frees the session on the node.

    A stream ends (``end_stream``, a bad view, a node error) but the session may live on: the
    next ``set_view`` opens a new stream on it, once the old call has finished (views sent
    before that wait for it), and ``frames`` then goes on with the new stream's frames."""

    def __init__(self, client: "RenderClient", resp: "pb.OpenSessionResponse"):
        self.client = client
        self.info = resp
        self.session_id = resp.session_id
        self._lock = threading.Lock()
        self._seq = 0
        # Guarded by _lock. The running call (None: none), its outgoing queue, and whether its
        # client side is still open for views.
        self._call = None
        self._q: Optional["queue.Queue"] = None
        self._open = False
        # Views for the next stream, sent when the running one has finished; and whether that
        # stream is half-closed after them (end_stream called meanwhile).
        self._pending: list = []
        self._pending_end = False
        self._streams = 0  # streams started
        self._ends = 0     # their ends that frames() has reported
        self._last_end = None  # the last end reported: _END or the grpc.RpcError
        # Every stream's frames in turn, each stream's end (_END or its error) after them.
        self._box: "queue.Queue" = queue.Queue()

    @staticmethod
    def _requests(q: "queue.Queue"):
        while True:
            u = q.get()
            if u is _END:
                return
            yield u

    def _send_locked(self, u: "pb.ViewUpdate") -> None:
        # REQUIRES: self._lock held.
        if self._call is None:
            self._start_locked([u], end=False)
        elif self._open:
            self._q.put(u)
        else:  # half-closed, not yet finished: the node allows one stream per session
            self._pending.append(u)

    def set_view(self, update: Optional["pb.ViewUpdate"] = None, **kw) -> int:
        """Sends a view (a ``ViewUpdate`` or ``make_view`` keywords); returns its sequence."""
        u = pb.ViewUpdate()
        u.CopyFrom(update if update is not None else make_view(**kw))
        with self._lock:
            self._seq += 1
            u.sequence = self._seq
            u.session_id = self.session_id
            self._send_locked(u)
        return u.sequence

    def send_raw(self, u: "pb.ViewUpdate") -> None:
        """Sends a message as is (tests: malformed updates)."""
        with self._lock:
            self._send_locked(u)

    def _start_locked(self, updates: list, end: bool) -> None:
        # REQUIRES: self._lock held, no call running. One pump thread per stream reads its frames.
        q: "queue.Queue" = queue.Queue()
        for u in updates:
            q.put(u)
        if end:
            q.put(_END)
        call = self.client.stub.Interact(self._requests(q), metadata=self.client._md)
        self._call, self._q, self._open = call, q, not end
        self._streams += 1
        threading.Thread(target=self._pump, args=(call, q), daemon=True).start()

    def _pump(self, call, q: "queue.Queue") -> None:
        end = _END
        try:
            for f in call:
                if f.error_code:
                    # The node ends the stream (render.proto, Frame.error_code): our side closes
                    # below, so that it can return the status instead of cancelling.
                    end = StreamError(f.error_code, f.error_message)
                    break
                self._box.put(f)
        except grpc.RpcError as e:
            end = e
        with self._lock:
            self._open = False  # later views go to the next stream
        q.put(_END)
        self._box.put(end)
        if isinstance(end, StreamError):
            # The call ends once the node has the half-close (at most 2 s after its error frame
            # it cancels); a new stream before that would be refused as the session's second.
            finished = threading.Event()
            if call.add_callback(finished.set) and not finished.wait(10):
                call.cancel()
        with self._lock:
            self._call, self._q = None, None
            if self._pending:
                pending, end_after = self._pending, self._pending_end
                self._pending, self._pending_end = [], False
                self._start_locked(pending, end_after)

    def frames(self, timeout: Optional[float] = None) -> Iterator[Frame]:
        """Decoded frames as they come. ``timeout``: seconds without a frame before
        ``TimeoutError`` (None: wait forever). Ends when the node ends the stream; raises
        ``grpc.RpcError`` with the node's status on failure, ``FrameError`` for a frame that
        does not hold what it says (the frames after it stay: call again to read them). May be
        called again to go on: with the next stream's frames after a ``set_view``, else it ends
        (or raises) again at once."""
        with self._lock:
            if self._streams == 0 and not self._pending:
                raise RuntimeError("set_view first")
        while True:
            with self._lock:
                over = self._ends == self._streams and not self._pending
            if over:
                if isinstance(self._last_end, grpc.RpcError):
                    raise self._last_end
                return
            try:
                item = self._box.get(timeout=timeout)
            except queue.Empty:
                raise TimeoutError(f"no frame for {timeout} s")
            if item is _END or isinstance(item, grpc.RpcError):
                with self._lock:
                    self._ends += 1
                    self._last_end = item
                if item is not _END:
                    raise item
                return
            yield decode_frame(item)

    def end_stream(self) -> None:
        """Half-closes the stream (or the next one, when views wait for it)."""
        with self._lock:
            if self._open:
                self._q.put(_END)
                self._open = False
            elif self._pending:
                self._pending_end = True

    def _drop_locked(self):
        # REQUIRES: self._lock held. Forgets views not yet sent; the running call, if any.
        self._pending, self._pending_end = [], False
        if self._q is not None:
            self._q.put(_END)
        self._open = False
        return self._call

    def cancel(self) -> None:
        """Drops the stream as a crashed client would (the node frees the session)."""
        with self._lock:
            call = self._drop_locked()
        if call is not None:
            call.cancel()

    def close(self) -> None:
        """Frees the session on the node; may be called again, and after its client's
        ``close`` (the node then frees it itself, as an idle session)."""
        with self._lock:
            call = self._drop_locked()
        if call is not None:
            call.cancel()
        try:
            self.client.stub.CloseSession(pb.CloseSessionRequest(session_id=self.session_id),
                                          timeout=self.client.timeout, metadata=self.client._md)
        except (grpc.RpcError, ValueError):  # ValueError: grpc's "closed channel"
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RenderClient(GrpcClient):
    """A connection to one gvx-render. Use :func:`connect`."""

    def __init__(self, channel: grpc.Channel, token: Optional[str] = None, timeout: float = 60.0):
        super().__init__(channel, pb_grpc.RenderStub(channel), token, timeout)

    def list_volumes(self) -> list:
        resp = self.stub.ListVolumes(bpb.ListVolumesRequest(), timeout=self.timeout, metadata=self._md)
        return list(resp.volumes)

    def open_session(self, volume: str, client_name: str = "gvx_client") -> Session:
        resp = self.stub.OpenSession(pb.OpenSessionRequest(volume_id=volume, client_name=client_name),
                                     timeout=self.timeout, metadata=self._md)
        return Session(self, resp)

    def render_image_frame(self, volume: str, update: Optional["pb.ViewUpdate"] = None,
                           pixel_format=pb.PIXEL_FORMAT_RGBA8, encoding=None,
                           timeout_ms: int = 0, timeout: Optional[float] = None, **kw) -> Frame:
        """One converged frame (RenderImage). ``pixel_format``: a ``PixelFormat`` or a name of
        ``PIXEL_FORMATS`` ("rgba8", "gray8", "gray16", "float32", "rgba_float32");
        ``encoding``: an ``ImageEncoding`` or "png"/"raw" (None: the node's default, PNG, or RAW
        for the float formats)."""
        req = pb.RenderImageRequest(volume_id=volume,
                                    pixel_format=_enum(PIXEL_FORMATS, pixel_format, "pixel format"),
                                    encoding=_enum(ENCODINGS, encoding, "encoding"),
                                    timeout_ms=timeout_ms)
        req.view.CopyFrom(update if update is not None else make_view(**kw))
        resp = self.stub.RenderImage(req, timeout=timeout or self.timeout, metadata=self._md)
        f = decode_frame(resp.frame)
        f.notes = tuple(resp.notes)
        return f

    def render_image(self, volume: str, update: Optional["pb.ViewUpdate"] = None, **kw):
        """One converged image: ``(image, depth)``. ``image`` is rgba (h, w, 4) uint8, or for
        ``pixel_format="gray16"`` / ``"float32"`` (MIP, MinIP, slice) the values (h, w) as
        uint16 / float32 in stored units (``render_image_frame(...).stored()`` applies the
        GRAY16 mapping, ``.modality()`` the rescale to HU); depth (h, w) float32 mm (None unless
        ``depth=True``). ``update``: a ``ViewUpdate``, else ``make_view`` keywords
        (``pixel_format``, ``encoding``, ``timeout_ms``, ``timeout`` go to the call)."""
        f = self.render_image_frame(volume, update, **kw)
        return (f.value if f.value is not None else f.rgba), f.depth

    def health(self, service: str = "") -> str:
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        stub = health_pb2_grpc.HealthStub(self.channel)
        resp = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=self.timeout)
        return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)


def connect(addr: str, token: Optional[str] = None, tls_ca: Optional[str] = None,
            tls_server_name: Optional[str] = None, timeout: float = 60.0,
            tls_cert: Optional[str] = None, tls_key: Optional[str] = None) -> RenderClient:
    """Opens a channel to a render node at ``addr`` ("host:port"). ``tls_ca``: PEM file of the
    CA (or self-signed certificate) to trust, which turns TLS on; ``token``: bearer token;
    ``tls_cert``/``tls_key``: PEM files of a client certificate for a node that requires
    mutual TLS (``gvx-render --tls-client-ca``)."""
    # The node allows a client's pings every 10 s (gvx-render --keepalive-*); one every 30 s
    # during calls ends a stream whose node's host vanished.
    channel = open_channel(addr, MAX_MESSAGE_BYTES, tls_ca, tls_server_name, tls_cert, tls_key,
                           keepalive_ms=30000)
    return RenderClient(channel, token=token, timeout=timeout)
