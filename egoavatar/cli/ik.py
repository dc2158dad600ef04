"""`egoavatar ik ...`: the IKSolver's mean pose into a bundle (its evaluation: `egoavatar eval ik`)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from egoavatar.bundle import AvatarBundle, register_component
from egoavatar.cli import evaluate
from egoavatar.cli.common import console, handle_errors
from egoavatar.ik_solver import IKConfig
from egoavatar.studio.mocap import load_clip, sequence_clips
from egoavatar.studio.retarget import retarget

app = typer.Typer(help="The IKSolver: mean pose (evaluation: egoavatar eval ik).", no_args_is_help=True)


def mean_pose(subject: str) -> np.ndarray:
    """θ̄: the mean of the subject's training motions (train_nohmd ∪ train_hmd), 25 fps."""
    char = AvatarBundle.open(subject).character()
    thetas = [retarget(load_clip(c), char, fps=25.0).numpy() for s in ("train_nohmd", "train_hmd") for c in sequence_clips(s)]
    theta = np.concatenate(thetas)
    mean = theta.mean(0)
    mean[:6] = 0.0  # the global DoFs are not regularised
    return mean


@app.command()
@handle_errors
def build(subject: Annotated[str, typer.Option(help="s1, s2 or s3.")] = "s1") -> None:
    """Compute the subject's mean training pose θ̄ and the IK defaults into its bundle (ik.json)."""
    bundle = AvatarBundle.open(subject)
    m = mean_pose(subject)
    (bundle.root / "ik.json").write_text(json.dumps({"mean_theta": [round(float(x), 6) for x in m],
                                                     "config": asdict(IKConfig())}, indent=1) + "\n")
    register_component(bundle.root, "ik", "ik.json", f"egoavatar ik build --subject {subject}", bundle.subject)
    console.print(f"wrote {bundle.root / 'ik.json'}")


@app.command("eval", hidden=True)
@handle_errors
def eval_cmd(
    dataset: Annotated[Path, typer.Option(help="A studio dataset directory (test_hmd).")],
    avatar: Annotated[str, typer.Option(help="Avatar bundle name or directory.")] = "s1",
    joints: Annotated[str, typer.Option(help="gt-noisy, or an .npz with joints_world [T,25,3] and confidence [T,25].")] = "gt-noisy",
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the figures here.")] = None,
) -> None:
    """The old spelling of `egoavatar eval ik` (its joints default to gt-noisy here)."""
    evaluate.ik(dataset, avatar, json_out, joints)
