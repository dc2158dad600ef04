"""`egoavatar character ...`: build, inspect and export the character model."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

from egoavatar.bundle import AvatarBundle, register_component
from egoavatar.character.build import build_character
from egoavatar.character.docs import skeleton_markdown
from egoavatar.character.export import export_posed
from egoavatar.cli.common import console, handle_errors
from egoavatar.paths import avatars_dir
from egoavatar.subjects import SUBJECTS, get_subject

app = typer.Typer(help="The avatar's character model (template, skeleton, weights, UVs, graph).",
                  no_args_is_help=True)

SubjectOpt = Annotated[str, typer.Option("--subject", "-s", help=f"Subject: {', '.join(SUBJECTS)}.")]
AvatarOpt = Annotated[
    str | None, typer.Option("--avatar", help="Avatar bundle name or directory (default: the subject's).")
]


def _load(subject: str, avatar: str | None):
    get_subject(subject)
    return AvatarBundle.open(avatar or subject).character()


@app.command()
@handle_errors
def build(
    subject: SubjectOpt = "s1",
    out: Annotated[Path | None, typer.Option(help="Bundle directory (default assets/avatars/SUBJECT).")] = None,
) -> None:
    """Build the character from the anny body model (needs the 'studio' extra) into a bundle."""
    subj = get_subject(subject)
    out = out or avatars_dir() / subj.name
    command = f"egoavatar character build --subject {subj.name}"
    if out != avatars_dir() / subj.name:
        command += f" --out {shlex.quote(str(out))}"
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=console) as bar:
        task = bar.add_task("starting", total=None)
        char = build_character(subj, command, progress=lambda m: bar.update(task, description=m))
    out.mkdir(parents=True, exist_ok=True)
    char.save(out / "character.safetensors")
    register_component(out, "character", "character.safetensors", command, subj.name)
    size = (out / "character.safetensors").stat().st_size / 1e6
    console.print(f"wrote {out / 'character.safetensors'} ({size:.2f} MB)")


@app.command()
@handle_errors
def info(
    subject: SubjectOpt = "s1",
    avatar: AvatarOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Counts and quality figures of a character (measured on the loaded data)."""
    facts = _load(subject, avatar).info()
    if as_json:
        sys.stdout.write(json.dumps(facts) + "\n")
        return
    for k, v in facts.items():
        console.print(f"[bold]{k}[/bold]: {v}", highlight=False)


@app.command()
@handle_errors
def export(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output .glb/.gltf/.ply/.obj file.")],
    subject: SubjectOpt = "s1",
    avatar: AvatarOpt = None,
    pose: Annotated[str, typer.Option(help="Named pose: rest, apose, tpose.")] = "tpose",
    mesh: Annotated[str, typer.Option(help="template (~4.9k vertices) or body (full resolution).")] = "template",
) -> None:
    """Export the posed character with UVs via trimesh."""
    char = _load(subject, avatar)
    path = export_posed(char, char.named_pose(pose), out, mesh=mesh)
    console.print(f"wrote {path}")


@app.command("dof-table")
@handle_errors
def dof_table(
    out: Annotated[Path | None, typer.Option(help="Write the markdown here instead of stdout.")] = None,
) -> None:
    """The 54-DoF table (names, axes, limits) as markdown: docs/SKELETON.md is this output."""
    text = skeleton_markdown()
    if out:
        out.write_text(text)
    else:
        sys.stdout.write(text)
