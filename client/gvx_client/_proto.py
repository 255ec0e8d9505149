"""The generated Python code of ``protocol/`` (``gvx.brickstore.v1``, ``gvx.render.v1``).

Stubs are not checked in: on first import this module runs ``grpc_tools.protoc`` over the
``.proto`` files into ``gvx_client/_generated/<hash>/`` (or, when the package folder is not
writable, ``$XDG_CACHE_HOME/gvx_client/<hash>/``), where ``<hash>`` is a digest of the proto
sources, so an edited ``.proto`` regenerates by itself. Generation writes a temporary folder and
renames it, so concurrent first imports are safe. The protocol folder is ``$GVX_PROTOCOL`` or
the repository's ``protocol/`` next to ``client/``.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import sys
import tempfile
from pathlib import Path

_PROTOS = ("gvx/brickstore/v1/brickstore.proto", "gvx/render/v1/render.proto")


def protocol_dir() -> Path:
    env = os.environ.get("GVX_PROTOCOL")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "protocol"


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    import grpc_tools

    h.update(getattr(grpc_tools, "__version__", "").encode())
    for rel in _PROTOS:
        h.update(rel.encode())
        h.update((root / rel).read_bytes())
    return h.hexdigest()[:16]


def _cache_parents():
    yield Path(__file__).resolve().parent / "_generated"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    yield Path(base) / "gvx_client"


def _generate(root: Path, dest: Path) -> None:
    from grpc_tools import protoc
    import grpc_tools

    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=dest.parent))
    wkt = Path(grpc_tools.__file__).parent / "_proto"
    args = ["protoc", f"-I{root}", f"-I{wkt}", f"--python_out={tmp}", f"--grpc_python_out={tmp}"]
    rc = protoc.main(args + [str(root / p) for p in _PROTOS])
    if rc != 0:
        raise RuntimeError(f"grpc_tools.protoc failed ({rc}) on {root}")
    try:
        os.rename(tmp, dest)
    except OSError:
        # Another process won the race; its output is identical.
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        if not dest.exists():
            raise


def _ensure_path() -> Path:
    root = protocol_dir()
    if not (root / _PROTOS[0]).exists():
        raise ImportError(f"GVX protocol files not found in {root} (set GVX_PROTOCOL)")
    digest = _digest(root)
    last_error = None
    for parent in _cache_parents():
        dest = parent / digest
        try:
            if not (dest / "gvx/brickstore/v1/brickstore_pb2.py").exists():
                _generate(root, dest)
        except OSError as e:
            last_error = e
            continue
        if str(dest) not in sys.path:
            sys.path.insert(0, str(dest))
        return dest
    raise ImportError(f"cannot generate the GVX protocol stubs: {last_error}")


_DIR = _ensure_path()
brickstore_pb2 = importlib.import_module("gvx.brickstore.v1.brickstore_pb2")
brickstore_pb2_grpc = importlib.import_module("gvx.brickstore.v1.brickstore_pb2_grpc")
render_pb2 = importlib.import_module("gvx.render.v1.render_pb2")
render_pb2_grpc = importlib.import_module("gvx.render.v1.render_pb2_grpc")
