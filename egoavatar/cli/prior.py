"""`egoavatar prior ...`: the MotionPrior between the detector and the IKSolver (train, export, settings)."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer

from egoavatar.cli.common import console, handle_errors
from egoavatar.dataset import StudioDataset
from egoavatar.errors import InvalidInputError, NotFoundError
from egoavatar.motion_prior import MotionPrior, prior_path
from egoavatar.training import motion_prior as mp

app = typer.Typer(help="The MotionPrior: a temporal model of the 25 joints learned from the motion library.",
                  no_args_is_help=True)

PAIRS = [Path(f"data/{s}_prior_pairs") for s in mp.SUBJECTS]
VAL = [Path(f"data/{s}_prior_val") for s in mp.SUBJECTS]


def _runs(datasets: list[Path], log) -> list[dict]:
    """Every detector of each dataset's subject run over it (cached beside the dataset)."""
    runs = []
    for d in datasets:
        subject = StudioDataset(d, "; make prior-data makes it").meta["subject"]
        runs += [mp.detections(m, d, log) for m in mp.detector_models(subject)]
    return runs


@app.command()
@handle_errors
def train(
    mode: Annotated[str, typer.Option(help="causal (live: past frames only) or windowed (videos: past and future).")] = "causal",
    kind: Annotated[str, typer.Option(help="tcn (temporal convolutions) or mlp (the flattened window).")] = "tcn",
    window: Annotated[int, typer.Option(help="Frames per window.")] = 32,
    width: Annotated[int, typer.Option()] = 192,
    minutes: Annotated[float, typer.Option(help="Training time of this run (it adds to earlier runs).")] = 20.0,
    lr: Annotated[float, typer.Option(help="Learning rate of this run (AdamW).")] = 1e-3,
    run: Annotated[Path | None, typer.Option(help="Run directory (resumed when it has a checkpoint).")] = None,
    pairs: Annotated[list[Path] | None, typer.Option(help="Captures whose detector errors are the corruption model.")] = None,
    val: Annotated[list[Path] | None, typer.Option(help="Captures for validation (never trained on).")] = None,
    motion_cache: Annotated[Path, typer.Option(help="The retargeted library (made on first use).")] = Path("data/prior/motion.npz"),
    seed: Annotated[int, typer.Option()] = 0,
    threads: Annotated[int, typer.Option(help="torch threads.")] = 1,
    causal_conv: Annotated[bool, typer.Option(help=(
        "tcn: convolutions that see no later frame (every frame's read-out is then causal)."))] = False,
    dense: Annotated[float, typer.Option(min=0.0, max=1.0, help=(
        "Weight of the loss over every frame's read-out against the reference frame's (tcn; causal needs "
        "--causal-conv)."))] = 0.0,
    p_real: Annotated[float, typer.Option(min=0.0, max=1.0, help=(
        "Share of training windows corrupted with the detectors' real errors (the others get Gaussian noise "
        "only, so the prior learns to keep good input and to denoise)."))] = mp.Corruption.p_real,
    noise_max_cm: Annotated[float, typer.Option(min=0.0, help=(
        "The largest σ (cm per axis) of the Gaussian noise a window gets (each window draws σ in [0, this]).")
    )] = mp.Corruption.noise_m[1] * 100,
    warmup_steps: Annotated[int, typer.Option(min=0, help=(
        "This run's linear warm-up of the rate, in steps (each run restarts AdamW)."))] = 0,
    min_lr_fraction: Annotated[float, typer.Option(min=0.0, max=1.0, help=(
        "Cosine decay of the rate to lr × this over the run's --steps or --minutes, whichever ends first "
        "(1: a constant rate)."))] = 1.0,
    init: Annotated[bool, typer.Option(help=(
        "A new run directory starts from the committed prior of this mode (its weights, steps and runs); "
        "--no-init starts from random weights."))] = True,
) -> None:
    """Train (or continue training) the MotionPrior on the motion library."""
    import torch

    torch.set_num_threads(max(1, threads))
    cfg = mp.PriorConfig(mode=mode, kind=kind, window=window, width=width, minutes=minutes, seed=seed, lr=lr,
                         causal_conv=causal_conv, dense=dense, p_real=p_real,
                         noise_max_m=noise_max_cm / 100, warmup_steps=warmup_steps,
                         min_lr_fraction=min_lr_fraction)
    out = run or Path(f"runs/prior/{mode}_{kind}")
    log = console.print
    pair_sets = [p for p in (pairs or PAIRS) if p.exists()]
    val_sets = [p for p in (val or VAL) if p.exists()]
    if not pair_sets or not val_sets:
        raise InvalidInputError("no prior_pairs / prior_val captures found (make prior-data)")
    seqs = mp.library_motion(motion_cache, log)
    pool = mp.ErrorPool.from_pairs(_runs(pair_sets, log))
    val_runs = _runs(val_sets, log)
    console.print(f"library: {len(seqs.joints)} frames in {seqs.seq.max() + 1} sequences; error pool "
                  f"{len(pool.err)} frames; validation {sum(len(r['gt']) for r in val_runs)} frames")
    command = "egoavatar prior " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    rec = mp.train(cfg, out, seqs, pool, val_runs, command, log, init=prior_path(mode) if init else None,
                   val_sets=[str(v) for v in val_sets])
    console.print(json.dumps(rec))


BLEND_LEGS_HELP = "The blend on the knees, ankles and toes (which the camera sees worst)."
SMOOTH_HELP = ("Windowed only: the width (σ, frames) of the zero-phase temporal filter over the blended joints, 0 for "
               "none (chosen on validation with benchmarks/prior_ablation.py).")

SMOOTH_SLOW_HELP = ("Windowed only: the filter's width (σ, frames) where a joint rests; --smooth is its width at speed, "
                    "and 0 (or --smooth's value) keeps one width.")
EURO_CUTOFF_HELP = ("Causal only: the One Euro filter's cutoff (cycles a frame) for a resting joint, 0 for no filter "
                    "(motion_prior.one_euro).")
EURO_BETA_HELP = "Causal only: how fast the One Euro filter's cutoff rises with a joint's speed ((cycles/frame) per cm/frame)."
SMOOTH_SPEED_HELP = ("Windowed only: the joint speed (cm a frame) over which the width goes from --smooth-slow to "
                     "--smooth (σ = smooth + (slow − smooth)·exp(−v / speed)).")


@app.command()
@handle_errors
def export(
    checkpoint: Annotated[Path, typer.Option(help="A run's best.pt.")],
    force: Annotated[bool, typer.Option(help="Replace the committed prior even if its validation is not better.")] = False,
    blend: Annotated[float, typer.Option(min=0.0, max=1.0, help=(
        "Weight of the prior's joints against the detector's where the detector saw the joint (chosen on "
        "validation with benchmarks/prior_ablation.py)."))] = 1.0,
    smooth: Annotated[float, typer.Option(min=0.0, help=SMOOTH_HELP)] = 0.0,
    blend_legs: Annotated[float | None, typer.Option(min=0.0, max=1.0, help=BLEND_LEGS_HELP + " Default: --blend.")] = None,
    smooth_slow: Annotated[float, typer.Option(min=0.0, help=SMOOTH_SLOW_HELP)] = 0.0,
    smooth_speed: Annotated[float, typer.Option(min=1e-3, help=SMOOTH_SPEED_HELP)] = 1.0,
    euro_cutoff: Annotated[float, typer.Option(min=0.0, help=EURO_CUTOFF_HELP)] = 0.0,
    euro_beta: Annotated[float, typer.Option(min=0.0, help=EURO_BETA_HELP)] = 0.0,
) -> None:
    """Export a run's best checkpoint to assets/models/motion_prior_{mode}.onnx when its validation is better."""
    import torch

    if not checkpoint.is_file():  # a run writes best.pt only for a step that beat its starting weights
        raise NotFoundError(f"no checkpoint {checkpoint}: the run did not improve on its starting weights, or did "
                            f"not run; the committed prior stays")
    saved = torch.load(checkpoint, weights_only=False)
    mode = saved["config"]["mode"]
    target = prior_path(mode)
    history = checkpoint.parent / "history.json"
    hist = json.loads(history.read_text()) if history.is_file() else {"runs": [], "history": []}
    if target.is_file() and not force:
        committed = MotionPrior(target)
        val_sets = [Path(v) for v in saved.get("val_sets", [])]
        new = saved["val"]
        if val_sets:  # both scored on the same detections of the checkpoint's validation captures (the detectors
            # may have changed since the run: its own figure would then be on other input)
            runs = _runs(val_sets, console.print)
            old = mp.refine_and_score(committed.network, runs)["val_cm"]  # the network alone, as the run scores
            net = mp.build_net(mp.PriorConfig(**saved["config"]))
            net.load_state_dict(saved["model"])
            new = mp.refine_and_score(mp.torch_refiner(net.eval()), runs)["val_cm"]
        else:
            old = committed.meta.get("val_mpjpe_cm", float("inf"))
        if new >= old:
            raise InvalidInputError(f"validation {new:.3f} cm is not better than the committed prior's "
                                    f"{old:.3f} cm; not replaced (--force to replace anyway)")
        console.print(f"validation {new:.3f} cm against the committed prior's {old:.3f} cm")
    out = mp.export_onnx(checkpoint, target, hist["runs"], blend, hist["history"], smooth, blend_legs, smooth_slow,
                         smooth_speed, euro_cutoff, euro_beta)
    console.print(f"wrote {out} (validation {saved['val']:.3f} cm at step {saved['step']})")


@app.command()
@handle_errors
def settings(
    mode: Annotated[str, typer.Option(help="causal or windowed: which committed prior.")],
    blend: Annotated[float | None, typer.Option(min=0.0, max=1.0, help="The prior's weight against the detector's "
                                                                        "joints (unchanged if not given).")] = None,
    smooth: Annotated[float | None, typer.Option(min=0.0, help=SMOOTH_HELP + " Unchanged if not given.")] = None,
    blend_legs: Annotated[float | None, typer.Option(min=0.0, max=1.0, help=(
        BLEND_LEGS_HELP + " Not given: unchanged where it was set apart from the blend, else it follows --blend."))] = None,
    smooth_slow: Annotated[float | None, typer.Option(min=0.0, help=SMOOTH_SLOW_HELP + " Unchanged if not given.")] = None,
    smooth_speed: Annotated[float | None, typer.Option(min=1e-3, help=SMOOTH_SPEED_HELP + " Unchanged if not given.")] = None,
    euro_cutoff: Annotated[float | None, typer.Option(min=0.0, help=EURO_CUTOFF_HELP + " Unchanged if not given.")] = None,
    euro_beta: Annotated[float | None, typer.Option(min=0.0, help=EURO_BETA_HELP + " Unchanged if not given.")] = None,
) -> None:
    """Set the committed prior's runtime settings (blend, windowed temporal filter) without retraining it."""
    path = prior_path(mode)
    command = f"egoavatar prior settings --mode {mode}" + (f" --blend {blend:g}" if blend is not None else "") + \
        (f" --smooth {smooth:g}" if smooth is not None else "") + \
        (f" --blend-legs {blend_legs:g}" if blend_legs is not None else "") + \
        (f" --smooth-slow {smooth_slow:g}" if smooth_slow is not None else "") + \
        (f" --smooth-speed {smooth_speed:g}" if smooth_speed is not None else "") + \
        (f" --euro-cutoff {euro_cutoff:g}" if euro_cutoff is not None else "") + \
        (f" --euro-beta {euro_beta:g}" if euro_beta is not None else "")
    meta = mp.write_settings(path, command, blend, smooth, blend_legs, smooth_slow, smooth_speed, euro_cutoff, euro_beta)
    slow = f" ({meta['smooth_slow']:g} at rest, speed {meta['smooth_speed']:g} cm/frame)" if meta["smooth_slow"] else ""
    euro = f", One Euro cutoff {meta['euro_cutoff']:g} beta {meta['euro_beta']:g}" if meta["euro_cutoff"] else ""
    console.print(f"{path}: blend {meta['blend']:g} (legs {meta['blend_legs']:g}), smooth {meta['smooth']:g} frames"
                  f"{slow}{euro}")
