"""`egoavatar pose ...`: train, export, evaluate and run the EgoPoseDetector."""

from __future__ import annotations

import shlex
import sys
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from egoavatar.bundle import resolve_bundle_dir
from egoavatar.cli import evaluate
from egoavatar.cli.common import FlipTestOpt, console, handle_errors
from egoavatar.errors import InvalidInputError
from egoavatar.training import pose_detector as T

app = typer.Typer(help="The EgoPoseDetector: generic pretraining, personalisation, ONNX export, evaluation.",
                  no_args_is_help=True)

RecipeOpt = Annotated[str, typer.Option(help="Training recipe: tiny (minutes, proves the pipeline) or default.")]
ResumeOpt = Annotated[bool, typer.Option(help="Continue from RUN/last.pt when it exists.")]
EpochsOpt = Annotated[int | None, typer.Option(help="Override the recipe's epochs.")]
MinutesOpt = Annotated[float | None, typer.Option(help="Override the recipe's training-time budget (minutes).")]
ThreadsOpt = Annotated[int, typer.Option(help="torch threads (2 on an idle 2-core machine; 1 when it is shared).")]
SizeOpt = Annotated[int | None, typer.Option(help="Network input side (multiple of 16; default 256).")]


def _command() -> str:
    """The producing command as `egoavatar pose ...` (also when run as `python -m egoavatar.cli.pose`)."""
    args = sys.argv[1:]
    if args[:1] == ["pose"]:
        args = args[1:]
    return "egoavatar pose " + " ".join(shlex.quote(a) for a in args)


@app.command()
@handle_errors
def pretrain(
    data: Annotated[Path, typer.Option(help="`egoavatar studio generic` output (or any studio dataset).")],
    run: Annotated[Path, typer.Option(help="Run directory: checkpoints, log.jsonl, curves.png.")] = Path("runs/pose/generic"),
    out: Annotated[Path | None, typer.Option(help="ONNX to write (default assets/models/pose_detector_generic.onnx); "
                                                  "the fp16 .safetensors weights, carrying the chain of runs, go "
                                                  "beside it.")] = None,
    recipe: RecipeOpt = "default",
    epochs: EpochsOpt = None,
    minutes: MinutesOpt = None,
    size: SizeOpt = None,
    init: Annotated[Path | None, typer.Option(help="Start from these weights (.safetensors or .pt; their chain "
                                                   "continues). Default: --out's committed weights, so pretraining "
                                                   "accumulates over runs.")] = None,
    fresh: Annotated[bool, typer.Option(help="Start a new network and a new chain (not from --out's weights).")] = False,
    val: Annotated[list[Path] | None, typer.Option(help="Validation datasets: motions outside the training data "
                                                        "(repeatable). The new detector replaces --out only when its "
                                                        "MPJPE on them is lower.")] = None,
    lr: Annotated[float | None, typer.Option(help="Override the recipe's peak learning rate.")] = None,
    warmup_steps: Annotated[int | None, typer.Option(help="Override the recipe's warm-up steps.")] = None,
    seed: Annotated[int, typer.Option()] = 0,
    threads: ThreadsOpt = 2,
    resume: ResumeOpt = True,
) -> None:
    """Pretrain the generic detector on many random people, one run of its training chain; adopt it as --out
    (ONNX, fp16 weights, the runs in the manifest beside it, curves over every run) when it validates better."""

    cfg = T.recipe(recipe, "pretrain", epochs=epochs, max_minutes=minutes, size=size, seed=seed, threads=threads,
                   lr=lr, warmup_steps=warmup_steps)
    target = out or T.generic_model_path()
    summary = T.pretrain_chain(cfg, T.find_datasets(data), target, run, _command(), init=init, fresh=fresh,
                               val=list(val or []), log=console.print, resume=resume)
    _report(summary, target)


def _report(summary: dict, target: Path) -> None:
    if not summary["adopted"]:
        console.print(f"not adopted: validation MPJPE {summary['val_mpjpe_cm']:.2f} cm ≥ the committed detector's "
                      f"{summary['committed_val_mpjpe_cm']:.2f} cm; the candidate stays in {summary['candidate']}")
        return
    old = summary["committed_val_mpjpe_cm"]
    console.print(f"adopted: wrote {target} (+ fp16 weights), run {summary['run']} of its chain in "
                  f"{target.parent / 'manifest.json'}"
                  + (f"; validation MPJPE {summary['val_mpjpe_cm']:.2f} cm (committed {old:.2f})" if old is not None else "")
                  + f"; curves {summary['curves']}")


@app.command()
@handle_errors
def personalize(
    data: Annotated[Path, typer.Option(help="The subject's train_hmd studio dataset (or a parted capture).")],
    subject: Annotated[str, typer.Option("--subject", "-s", help="Subject whose bundle gets the detector.")] = "s1",
    init: Annotated[Path | None, typer.Option(help="Initial weights (.safetensors or .pt). Default: the bundle's "
                                                   "committed pose_detector.safetensors (the training chain "
                                                   "continues), else assets/models/pose_detector_generic.safetensors.")] = None,
    run: Annotated[Path | None, typer.Option(help="Run directory (default runs/pose/SUBJECT).")] = None,
    bundle: Annotated[Path | None, typer.Option(help="Avatar bundle directory (default assets/avatars/SUBJECT).")] = None,
    val: Annotated[list[Path] | None, typer.Option(help="Validation datasets: motions outside the training data "
                                                        "(repeatable). The new detector replaces the committed one "
                                                        "only when its MPJPE on them is lower.")] = None,
    recipe: RecipeOpt = "default",
    epochs: EpochsOpt = None,
    minutes: MinutesOpt = None,
    lr: Annotated[float | None, typer.Option(help="Override the recipe's peak learning rate.")] = None,
    rehearsal: Annotated[Path | None, typer.Option(help="Generic data (`studio generic` output) to mix into the "
                                                        "subject's frames: keeps the pretraining's pose variety.")] = None,
    rehearsal_frames: Annotated[int | None, typer.Option(help="How many generic frames to mix in (default: as many "
                                                              "as the subject's, with --rehearsal).")] = None,
    leg_weight: Annotated[float, typer.Option(help="The knees', ankles' and toes' weight in the joint losses "
                                                   "against the other joints' (1: all equal).")] = 1.0,
    flip_distill: Annotated[float, typer.Option(min=0.0, max=1.0, help=(
        "Share of the loss given to a teacher: the starting weights' flip-test outputs (the crop and its mirror, "
        "merged), so that the new detector runs in one pass at the flip test's accuracy (it is then marked to run "
        "without the flip test, and validated that way; 0: off)."))] = 0.0,
    seed: Annotated[int, typer.Option()] = 0,
    threads: ThreadsOpt = 2,
    resume: ResumeOpt = True,
) -> None:
    """Fine-tune the detector on the subject's data; adopt it into the bundle as `pose_detector` (with fp16 weights
    to continue from and the chain of runs in the manifest) when it validates better than the committed one."""

    bundle_dir = bundle or resolve_bundle_dir(subject)
    datasets = T.find_datasets(data)
    if rehearsal is not None and rehearsal_frames is None:
        rehearsal_frames = sum(T.dataset_frames(d) for d in datasets)
    if rehearsal is None and rehearsal_frames:
        raise InvalidInputError("--rehearsal-frames needs --rehearsal DIR (the generic data)")
    cfg = T.recipe(recipe, "personalize", epochs=epochs, max_minutes=minutes, seed=seed, threads=threads,
                   rehearsal_frames=rehearsal_frames, lr=lr)
    if leg_weight <= 0:
        raise InvalidInputError(f"--leg-weight must be positive, got {leg_weight}")
    cfg = replace(cfg, weights=replace(cfg.weights, legs=leg_weight, flip_distill=flip_distill))
    summary = T.personalize(cfg, datasets, bundle_dir, run or Path("runs/pose") / subject, subject, _command(),
                            init=init, val=list(val or []), rehearsal=rehearsal, log=console.print, resume=resume)
    _report(summary, bundle_dir / "pose_detector.onnx")


@app.command()
@handle_errors
def export(
    checkpoint: Annotated[Path, typer.Argument(help="A run's best.pt / last.pt.")],
    out: Annotated[Path, typer.Option(help="ONNX file to write.")],
    weights: Annotated[bool, typer.Option(help="Also write .safetensors weights beside it.")] = False,
) -> None:
    """Export a checkpoint to ONNX (opset 17) with the detector's metadata."""

    T.export_onnx(checkpoint, out, out.with_suffix(".safetensors") if weights else None)
    console.print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")


@app.command("eval", hidden=True)
@handle_errors
def eval_cmd(
    data: Annotated[Path, typer.Option("--dataset", "--data", help="A test_hmd studio dataset.")],
    avatar: Annotated[str, typer.Option(help="Avatar bundle name or directory.")] = "s1",
    json_out: Annotated[Path | None, typer.Option("--json", "--json-out", help="Write the metrics here.")] = None,
    generic: Annotated[Path | None, typer.Option(help="Generic ONNX (default assets/models/...).")] = None,
    threads: Annotated[int, typer.Option(help="onnxruntime threads.")] = 1,
    every: Annotated[int, typer.Option(help="Evaluate every n-th frame.")] = 1,
    flip_test: FlipTestOpt = None,
) -> None:
    """The old spelling of `egoavatar eval pose`."""
    evaluate.pose(data, avatar, json_out, generic, flip_test, threads, every)


if __name__ == "__main__":  # pragma: no cover
    app()
