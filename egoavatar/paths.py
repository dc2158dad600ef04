"""Where the committed assets live: EGOAVATAR_ASSETS, else the copy an installed wheel carries
(``egoavatar/assets``, setup.py), else the checkout's ``assets/`` (editable installs, the tests)."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGED_ASSETS = Path(__file__).resolve().parent / "assets"


def assets_dir() -> Path:
    if "EGOAVATAR_ASSETS" in os.environ:
        return Path(os.environ["EGOAVATAR_ASSETS"])
    return PACKAGED_ASSETS if PACKAGED_ASSETS.is_dir() else REPO_ROOT / "assets"


def avatars_dir() -> Path:
    return assets_dir() / "avatars"


def repo_relative(path: str | Path) -> str:
    """A path as manifests and READMEs show it: relative to the repository when inside it."""
    p = Path(path).resolve()
    return str(p.relative_to(REPO_ROOT)) if p.is_relative_to(REPO_ROOT) else str(path)
