from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from egoavatar.bundle import AvatarBundle


@pytest.fixture(scope="session")
def s1():
    """The committed S1 character."""
    return AvatarBundle.open("s1").character()


@pytest.fixture(scope="session")
def anny_model():
    pytest.importorskip("anny", reason="the [studio] extra is installed by make setup")
    from egoavatar.character.build import load_anny

    return load_anny()
