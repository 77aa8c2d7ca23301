"""Generate the Python protobuf and gRPC code of ``protos/`` into ``client/geco_client/proto``.

``make proto`` runs this; ``tests/server/grpc/test_grpc_generated.py`` runs it into a temporary
folder and fails if the committed code differs. The output depends on the grpcio-tools
version (it is written into the files), so that version is pinned in the test extra.

The ``-I geco_client/proto=protos`` mapping makes protoc name the files
``geco_client/proto/geco/v1/policy.proto`` …, so the generated imports are absolute imports of
the ``geco_client.proto`` package (plain ``geco.v1`` would clash with the ``geco`` library).

Usage: ``python protos/generate.py [--out DIR]`` (default: ``client/``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROTO_ROOT = ROOT / "protos"
#: The .proto sources, relative to ``protos/``.
PROTOS = ("geco/v1/policy.proto", "inference/grpc_inference.proto", "lerobot/services.proto")
#: Where the sources live in the Python package namespace.
PACKAGE_PREFIX = "geco_client/proto"
#: The generated files, relative to the output folder.
GENERATED = tuple(
    f"{PACKAGE_PREFIX}/{proto[: -len('.proto')]}{suffix}"
    for proto in PROTOS
    for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py")
)


def generate(out: Path) -> list[Path]:
    """Run protoc (grpcio-tools) on ``PROTOS`` into ``out``; the files written."""
    from grpc_tools import protoc

    out.mkdir(parents=True, exist_ok=True)
    args = [
        "grpc_tools.protoc",
        f"-I{PACKAGE_PREFIX}={PROTO_ROOT}",
        f"-I{Path(protoc.__file__).parent / '_proto'}",  # google/protobuf/*.proto
        f"--python_out={out}",
        f"--pyi_out={out}",
        f"--grpc_python_out={out}",
        *(str(PROTO_ROOT / p) for p in PROTOS),
    ]
    code = protoc.main(args)
    if code != 0:
        raise RuntimeError(f"protoc failed with exit code {code}: {' '.join(args)}")
    return [out / name for name in GENERATED]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "client")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path.relative_to(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
