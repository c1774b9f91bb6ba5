"""gRPC stubs generated from the repository's proto/ at import time.

The .proto files are the single source of truth, so nothing generated is
committed: on first import the stubs are compiled with grpcio-tools into a
cache directory keyed by the protos' content, and that directory is put on
sys.path. `CYBO_PROTO_DIR` overrides where the protos are (default: the
repository's `proto/`, two levels above this package).
"""

from __future__ import annotations

import hashlib
import importlib
import os
import sys
import tempfile
from pathlib import Path

_FILES = ["geometry", "observation", "plan", "workspace", "segmenter"]


def proto_dir() -> Path:
    env = os.environ.get("CYBO_PROTO_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "proto"


def _generate() -> Path:
    from grpc_tools import protoc  # imported here: only needed to build

    root = proto_dir()
    sources = [root / "cybo" / "v1" / f"{name}.proto" for name in _FILES]
    missing = [str(s) for s in sources if not s.is_file()]
    if missing:
        raise FileNotFoundError(f"proto files not found (set CYBO_PROTO_DIR): {missing}")
    digest = hashlib.sha256(b"".join(s.read_bytes() for s in sources)).hexdigest()[:16]
    cache = Path(os.environ.get("CYBO_STUB_CACHE", Path(tempfile.gettempdir()) / "cybo-sam3-stubs")) / digest
    marker = cache / ".complete"
    if not marker.exists():
        cache.mkdir(parents=True, exist_ok=True)
        include = Path(protoc.__file__).parent / "_proto"
        args = [
            "protoc",
            f"-I{root}",
            f"-I{include}",
            f"--python_out={cache}",
            f"--grpc_python_out={cache}",
            *[str(s.relative_to(root)) for s in sources],
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed on {root}")
        for d in [cache / "cybo", cache / "cybo" / "v1"]:
            (d / "__init__.py").touch()
        marker.touch()
    return cache


_cache = _generate()
if str(_cache) not in sys.path:
    sys.path.insert(0, str(_cache))

observation_pb2 = importlib.import_module("cybo.v1.observation_pb2")
workspace_pb2 = importlib.import_module("cybo.v1.workspace_pb2")
segmenter_pb2 = importlib.import_module("cybo.v1.segmenter_pb2")
segmenter_pb2_grpc = importlib.import_module("cybo.v1.segmenter_pb2_grpc")
