"""Every producing command registered in a committed manifest is a real command of the CLI."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest
from typer.testing import CliRunner

from egoavatar.cli.main import app

ROOT = Path(__file__).resolve().parents[1]
MANIFESTS = sorted((ROOT / "assets").rglob("manifest.json"))


def commands() -> list[tuple[str, str]]:
    out = []
    for m in MANIFESTS:
        data = json.loads(m.read_text())
        for name, comp in data.get("components", {}).items():
            out.append((f"{m.parent.name}/{name}", comp["command"]))
    return out


@pytest.mark.parametrize(("component", "command"), commands())
def test_manifest_commands_exist(component, command):
    argv = shlex.split(command)
    assert argv[0] == "egoavatar", command
    words = [a for a in argv[1:3] if not a.startswith("-")]
    r = CliRunner().invoke(app, [*words, "--help"])
    assert r.exit_code == 0, (component, command, r.output)
    # and every option it uses is one the command knows
    for opt in (a.split("=")[0] for a in argv if a.startswith("--")):
        assert opt in r.output, (component, opt)


def test_there_are_committed_manifests():
    assert len(commands()) >= 5


def test_the_two_pose_evaluation_commands_take_the_same_options():
    """`egoavatar eval pose` and its old spelling `egoavatar pose eval` (hidden, the same function) take --dataset,
    --avatar, --json, --generic."""
    for words in (["pose", "eval"], ["eval", "pose"]):
        r = CliRunner().invoke(app, [*words, "--help"], terminal_width=200)
        assert r.exit_code == 0, r.output
        for opt in ("--dataset", "--avatar", "--json", "--generic"):
            assert opt in r.output, (words, opt)
    missing = CliRunner().invoke(app, ["pose", "eval", "--dataset", "/nonexistent/dir", "--json", "/tmp/x.json"])
    assert missing.exit_code != 0 and "Traceback" not in missing.output
