"""``egoavatar-service NAME`` (or ``python -m services NAME``): the one entry point of every service, as
installed (the image, a wheel) or from a checkout. NAME: pose, ik, geometry, render (the stage services,
``services/<stage>/server.py``) or gateway (``services/gateway/server.py``); configuration from EGOAVATAR_*."""

from __future__ import annotations

import importlib
import sys

from egoavatar.pipeline.warmup import seed_numba_cache

SERVICES = ("pose", "ik", "geometry", "render", "gateway")


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or args[0] not in SERVICES:
        print(f"usage: egoavatar-service {{{','.join(SERVICES)}}}", file=sys.stderr)
        sys.exit(2)
    seed_numba_cache()
    importlib.import_module(f"services.{args[0]}.server").main()


if __name__ == "__main__":
    main()
