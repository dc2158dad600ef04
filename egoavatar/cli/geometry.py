"""`egoavatar geometry ...`: train and export the MotionDeformer, evaluate the avatar geometry (P2SD, IoU)."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer

from egoavatar.bundle import AvatarBundle
from egoavatar.cli.common import console, handle_errors
from egoavatar.evaluation.geometry import evaluate_geometry
from egoavatar.training import motion_deformer as T

app = typer.Typer(help="Avatar geometry: MotionDeformer training/export, EgoDeformer, P2SD evaluation.",
                  no_args_is_help=True)

AvatarOpt = Annotated[str, typer.Option("--avatar", help="Avatar bundle name or directory.")]


def _command(name: str) -> str:
    return f"egoavatar geometry {name} " + " ".join(shlex.quote(a) for a in sys.argv[2:])


@app.command()
@handle_errors
def train(
    dataset: Annotated[Path, typer.Option(help="A studio train_nohmd dataset with dome views.")] = Path(
        "data/s1_train_nohmd_geo"),
    out: Annotated[Path, typer.Option(help="Run directory (checkpoint.pt, log.jsonl, loss.png).")] = Path(
        "runs/motion_deformer/default"),
    avatar: AvatarOpt = "s1",
    recipe: Annotated[str, typer.Option(help="Training recipe: tiny (minutes) or default (≤ 60 CPU minutes).")] = "default",
    steps: Annotated[int | None, typer.Option(help="Override the recipe's steps.")] = None,
    max_minutes: Annotated[float | None, typer.Option(help="Override the recipe's time budget.")] = None,
    max_frames: Annotated[int | None, typer.Option(help="Only the first N frames of the dataset.")] = None,
    seed: Annotated[int, typer.Option()] = 0,
    fresh: Annotated[bool, typer.Option(help="Ignore an existing checkpoint instead of resuming it.")] = False,
    export: Annotated[bool, typer.Option(help="Export to the avatar bundle when done.")] = False,
) -> None:
    """Train (or resume) the MotionDeformer on multi-view silhouettes and ground-truth surfaces."""
    overrides = {k: v for k, v in (("steps", steps), ("max_minutes", max_minutes), ("max_frames", max_frames))
                 if v is not None}
    cfg = T.recipe(recipe, seed=seed, **overrides)
    bundle = AvatarBundle.open(avatar)
    ck = T.train(cfg, dataset, out, bundle.character(), resume=not fresh, log=lambda m: console.print(m, highlight=False))
    console.print(f"checkpoint {ck}; loss curves {ck.parent / 'loss.png'}")
    if export:
        path = T.export_to_bundle(ck, bundle.root, bundle.character(),
                                  f"egoavatar geometry export --checkpoint {shlex.quote(str(ck))} --avatar {avatar}")
        console.print(f"wrote {path}")


@app.command("export")
@handle_errors
def export_cmd(
    checkpoint: Annotated[Path, typer.Option(help="A MotionDeformer checkpoint.pt.")] = Path(
        "runs/motion_deformer/default/checkpoint.pt"),
    avatar: AvatarOpt = "s1",
) -> None:
    """Export a checkpoint to ONNX into the avatar bundle (component ``motion_deformer``)."""
    bundle = AvatarBundle.open(avatar, verify=False)
    path = T.export_to_bundle(checkpoint, bundle.root, bundle.character(), _command("export"))
    console.print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")


def eval_geometry(avatar: str | Path, dataset: str | Path, json_out: str | Path | None = None,
                  preset: str = "both", theta: str = "gt", every: int = 4, quality_frames: int = 4,
                  seed: int = 0, log=lambda m: None, mask: str = "detector") -> dict:
    """LBS vs MotionDeformer vs + EgoDeformer on a test_hmd dataset -> the metrics dict (written as JSON)."""
    return evaluate_geometry(avatar, Path(dataset), None if json_out is None else Path(json_out), preset, theta,
                             every, quality_frames, seed, log, mask)


@app.command("eval", hidden=True)
@handle_errors
def eval_cmd(
    dataset: Annotated[Path, typer.Option(help="A studio test_hmd dataset (ego view + ground truth).")] = Path(
        "data/s1_test_hmd"),
    avatar: AvatarOpt = "s1",
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the metrics here.")] = None,
    preset: Annotated[str, typer.Option(help="EgoDeformer preset: realtime, quality or both.")] = "both",
    theta: Annotated[str, typer.Option(help="θ source: detector (detector + IK, the pipeline's), gt, ik-gt-noisy, "
                                            "or a .npy file [T, 54].")] = "detector",
    mask: Annotated[str, typer.Option(help="EgoDeformer target: detector (the pipeline's) or gt silhouettes.")] = "detector",
    every: Annotated[int, typer.Option(help="Evaluate every N-th frame (the realtime EgoDeformer runs on all).")] = 4,
    quality_frames: Annotated[int, typer.Option(help="Frames the 1000-iteration quality preset runs on.")] = 4,
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """P2SD (cm, head excluded) and ego-silhouette IoU of each geometry stage, and their ms per frame."""
    result = eval_geometry(avatar, dataset, json_out, preset, theta, every, quality_frames, seed,
                           log=lambda m: console.print(m, highlight=False), mask=mask)
    sys.stdout.write(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":  # pragma: no cover
    app()
