"""Where the committed assets live (overridable with EGOAVATAR_ASSETS)."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def assets_dir() -> Path:
    return Path(os.environ.get("EGOAVATAR_ASSETS", REPO_ROOT / "assets"))


def avatars_dir() -> Path:
    return assets_dir() / "avatars"
