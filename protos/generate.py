"""Generate egoavatar/v1/*_pb2*.py from protos/egoavatar/v1/*.proto with grpcio-tools."""

from __future__ import annotations

import sys
from pathlib import Path

from grpc_tools import protoc

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    protos = sorted(str(p.relative_to(ROOT / "protos")) for p in (ROOT / "protos").rglob("*.proto"))
    args = ["grpc_tools.protoc", f"-I{ROOT / 'protos'}", f"--python_out={ROOT}", f"--pyi_out={ROOT}",
            f"--grpc_python_out={ROOT}", *protos]
    rc = protoc.main(args)
    if rc == 0:
        print(f"generated {len(protos)} proto file(s) into {ROOT / 'egoavatar' / 'v1'}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
