"""Generate the Python code for ``protos/csp/v1/*.proto`` into ``protos/csp_protos/v1/``.

Why a module of its own: the build (``setup.py``'s ``build_py`` step, which also runs for
editable installs) and a developer (``python protos/csp_protos/_generate.py``) must produce
byte-identical code with the same ``grpcio-tools``, so there is exactly one recipe. It uses
only the standard library and ``grpc_tools`` so ``setup.py`` can load it by file path before
anything is installed.

protoc's virtual-path mapping ``-Icsp_protos/v1=protos/csp/v1`` makes the generated modules
import each other as ``csp_protos.v1.*`` (``csp`` is another project's name on PyPI) while the
proto package, and so every name on the wire, stays ``csp.v1``.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

PROTOS_ROOT = Path(__file__).resolve().parent.parent  # .../protos
PROTO_DIR = PROTOS_ROOT / "csp" / "v1"
OUT_PACKAGE = PROTOS_ROOT / "csp_protos" / "v1"
VIRTUAL = "csp_protos/v1"
GENERATED_SUFFIXES = ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py")


def proto_files(proto_dir: Path = PROTO_DIR) -> list[Path]:
    return sorted(proto_dir.glob("*.proto"))


def is_stale(proto_dir: Path = PROTO_DIR, out_dir: Path = OUT_PACKAGE) -> bool:
    """True when a generated module is missing or older than its ``.proto``."""
    for proto in proto_files(proto_dir):
        for suffix in GENERATED_SUFFIXES:
            target = out_dir / (proto.stem + suffix)
            if not target.exists() or target.stat().st_mtime < proto.stat().st_mtime:
                return True
    return False


def generate(proto_dir: Path = PROTO_DIR, out_dir: Path = OUT_PACKAGE) -> list[Path]:
    """Run protoc (from grpcio-tools) and move the results into ``out_dir`` atomically.

    Generating into a temporary directory first means a concurrent import never sees a
    half-written module, and two builds racing each other both end with complete files.
    """
    try:
        import grpc_tools
        from grpc_tools import protoc
    except ImportError as exc:  # pragma: no cover - exercised only without grpcio-tools
        raise RuntimeError(
            "generating csp_protos needs grpcio-tools (pip install -c constraints/dev.txt grpcio-tools)"
        ) from exc
    protos = proto_files(proto_dir)
    if not protos:
        raise RuntimeError(f"no .proto files under {proto_dir}")
    wkt_include = Path(grpc_tools.__file__).resolve().parent / "_proto"
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    with tempfile.TemporaryDirectory(prefix=".gen-", dir=out_dir) as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{wkt_include}",
            f"-I{VIRTUAL}={proto_dir}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            *[f"{VIRTUAL}/{p.name}" for p in protos],
        ]
        code = protoc.main(args)
        if code != 0:
            raise RuntimeError(f"protoc failed with exit code {code}: {' '.join(args)}")
        produced = Path(tmp) / VIRTUAL
        for path in sorted(produced.iterdir()):
            if not path.name.endswith(GENERATED_SUFFIXES):
                continue
            target = out_dir / path.name
            staged = out_dir / f".{path.name}.tmp"
            shutil.copyfile(path, staged)
            os.replace(staged, target)
            written.append(target)
    return written


def main() -> int:
    for path in generate():
        print(f"generated {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
