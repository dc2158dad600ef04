"""The generic studio: many random people for pretraining the EgoPoseDetector.

Random anny phenotypes (built on the fly: needs the ``studio`` extra), random garment colours and
patterns, random lighting and floors, random clips from the ``generic`` pool (never the test
clips), ego camera only. One sub-dataset per person: ``DIR/person_NNN/``.

Pose variety. The pool holds 24 CMU clips; a detector trained on them alone learns those poses (it
fits held-out frames of its training motions three times better than unseen motions). So each
person's motion is, with ``pose_variety`` > 0, a new one built from the clips (``perturb_motion``):
either arm may come from another pool clip at another time (the root and spine stay with the clip),
and every joint angle but the root's gets a smooth random offset (a sum of two low-frequency sinusoids
per DoF, amplitude ``pose_variety`` × the DoF's range), clipped to the skeleton's limits — motions
nobody performed but the body can. With ``leg_swap`` > 0 both legs may come from another clip too
(the lower body is where a detector trained on the clips errs most: knees and feet far from the
camera), and ``ground_feet`` then shifts the root vertically, frame by frame, so that the lowest foot
point is as high above the floor as the clip's was (no feet through the floor, contacts kept).
Without it (``leg_swap`` = 0) the legs stay with the clip and the motions are those of earlier sets,
bit for bit.

Cost. The cloth is simulated through every 25-fps frame of a person's motion (three clips, about a
minute), so a person costs ~70 s per core whatever its frame count. ``clip_seconds`` > 0 cuts the
motion to one random window of that length (``window_motion``) before anything else: with 16-s
windows and 100 frames a person took ~35 s per core instead of ~70 in a 6-person pilot (the rendering
is then most of it); session 9's 96 people took 40.5 min in two shards (~50 s per person per core, two
captures beside them for the first 25 min).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from egoavatar.character import skeleton as S
from egoavatar.character.build import build_character
from egoavatar.errors import InvalidInputError
from egoavatar.studio.appearance import Lighting, Look, random_lighting, random_look
from egoavatar.studio.capture import FPS, CaptureConfig, capture, sequence_motion
from egoavatar.studio.mocap import sequence_clips
from egoavatar.subjects import Subject, random_subject

ARM_DOFS = {side: np.array([i for i, n in enumerate(S.DOF_NAMES) if n.startswith(f"{side}_") and
                            n.split("_")[1] in ("clavicle", "shoulder", "elbow", "forearm", "wrist")])
            for side in ("left", "right")}
LEG_DOFS = np.array([i for i, n in enumerate(S.DOF_NAMES) if n.split("_")[0] in ("left", "right") and
                     n.split("_")[1] in ("hip", "knee", "ankle", "toes")])
FOOT_KEYPOINTS = tuple(S.KEYPOINT_NAMES.index(f"{s}_{k}") for s in ("left", "right") for k in ("ankle", "toe"))


def perturb_motion(
    theta: np.ndarray, donors: list[np.ndarray], rng: np.random.Generator,  # [T, 54], each [T_k, 54]
    variety: float = 0.08, arm_swap: float = 0.35, fps: float = FPS, leg_swap: float = 0.0,
) -> np.ndarray:  # [T, 54] float32
    """A new motion from ``theta``: arms (and, with ``leg_swap``, both legs) swapped in from ``donors`` and smooth
    per-DoF offsets, within the limits. ``leg_swap`` = 0 draws nothing more from ``rng`` than before it existed."""
    theta = np.array(theta, dtype=np.float32, copy=True)
    T = len(theta)
    _j, _a, lo, hi = S.dof_tables()
    parts = list(ARM_DOFS.values()) + ([LEG_DOFS] if leg_swap > 0 else [])
    chance = [arm_swap, arm_swap] + ([leg_swap] if leg_swap > 0 else [])
    for idx, p in zip(parts, chance, strict=True):
        if donors and rng.random() < p:
            d = donors[int(rng.integers(len(donors)))]
            start = int(rng.integers(len(d)))
            theta[:, idx] = d[(start + np.arange(T)) % len(d)][:, idx]
    if variety > 0:
        t = np.arange(T, dtype=np.float64)[:, None] / fps  # seconds
        joints = np.arange(6, S.NUM_DOF)
        offset = np.zeros((T, len(joints)))
        for _ in range(2):
            freq = rng.uniform(0.05, 0.4, len(joints))  # Hz: slower than the motion itself
            phase = rng.uniform(0, 2 * np.pi, len(joints))
            offset += rng.uniform(0.3, 1.0, len(joints)) * np.sin(2 * np.pi * freq * t + phase)
        offset *= 0.5 * variety * (hi[joints] - lo[joints])
        # within the limits (a clip's own angle beyond a limit is kept, not pulled in)
        cur = theta[:, joints]
        theta[:, joints] = np.clip(cur + offset, np.minimum(lo[joints], cur), np.maximum(hi[joints], cur))
    return theta


def ground_feet(
    keypoints: Callable[[np.ndarray], np.ndarray], theta: np.ndarray, reference: np.ndarray,  # [T, 54] each
) -> np.ndarray:  # [T, 54] float32
    """``theta`` with its root shifted vertically (y up) so that, in every frame, the lowest ankle/toe keypoint is as
    high as in ``reference`` (the clip it was made from). ``keypoints``: θ [T, 54] -> world keypoints [T, 25, 3]."""
    if theta.shape != reference.shape:
        raise InvalidInputError(f"theta {theta.shape} and reference {reference.shape} differ")
    low = keypoints(theta)[:, FOOT_KEYPOINTS, 1].min(axis=1)
    ref = keypoints(reference)[:, FOOT_KEYPOINTS, 1].min(axis=1)
    out = np.array(theta, dtype=np.float32, copy=True)
    out[:, 1] += (ref - low).astype(np.float32)  # root_ty: the world translation's y
    return out


def character_keypoints(char) -> Callable[[np.ndarray], np.ndarray]:
    """``char.keypoints`` with numpy in and out: θ [T, 54] -> world keypoints [T, 25, 3]."""
    def run(theta: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return char.keypoints(torch.from_numpy(np.asarray(theta, np.float32))).numpy()
    return run


def window_motion(
    theta: np.ndarray, spans: list[dict], start: int, length: int,  # [T, 54], the clips' spans in theta's frames
) -> tuple[np.ndarray, list[dict]]:  # [min(length, T − start), 54], the spans that overlap it, in its frames
    """Frames start..start+length of a motion, with its clip spans cut and shifted to match."""
    if not (0 <= start < len(theta)) or length < 1:
        raise InvalidInputError(f"window {start}+{length} is outside a motion of {len(theta)} frames")
    end = min(start + length, len(theta))
    out = []
    for sp in spans:
        a, b = max(sp["start"], start), min(sp["start"] + sp["frames"], end)
        if b > a:
            out.append({**sp, "start": a - start, "frames": b - a})
    return theta[start:end], out


@dataclass(frozen=True)
class PersonPlan:
    """Everything random about one generic person, drawn up front (so shards and resumes agree)."""

    index: int
    subject: Subject
    style: str  # whose clothing layout and dynamics
    clips: list[str]  # from the generic pool
    donor_clips: list[str]  # other pool clips the arms may come from (pose variety)
    look: Look
    lighting: Lighting
    outdoor: bool
    hmd: bool
    motion_rng: dict  # the state perturb_motion's generator continues from (after choosing the donors)
    capture_seed: int  # the capture's (cloth noise)

    @property
    def name(self) -> str:
        return f"person_{self.index:03d}"


def plan_people(people: int, seed: int = 0, protocol: int = 1) -> list[PersonPlan]:
    """The ``people`` random people of a generic capture with ``seed``, in order (pure: no files, no meshes), doing
    clips of ``protocol``'s generic pool (2: the whole library but its test and the motion prior's clips)."""
    rng = np.random.default_rng(seed)
    pool = sequence_clips("generic", protocol)
    plans = []
    for i in range(people):
        subject, style = random_subject(rng, f"generic{i:03d}")
        clips = [str(c) for c in rng.choice(pool, size=min(3, len(pool)), replace=False)]
        look, lighting = random_look(rng), random_lighting(rng)
        outdoor = bool(rng.random() < 0.3)
        hmd = bool(rng.random() < 0.7)
        # the motion's own generator, seeded by (seed, person) rather than drawn from ``rng``: the people of
        # a seed are the same with and without pose variety (and as before it existed)
        prng = np.random.default_rng([seed, i])
        donor_clips = [str(c) for c in prng.choice([c for c in pool if c not in clips], size=2, replace=False)]
        plans.append(PersonPlan(i, subject, style, clips, donor_clips, look, lighting, outdoor, hmd,
                                prng.bit_generator.state, int(rng.integers(1 << 31))))
    return plans


def capture_generic(out: Path, people: int, frames: int, seed: int = 0, ego_scale: float = 0.25, workers: int = 2,
                    progress: Callable[[int, int], None] | None = None, command: str = "",
                    pose_variety: float = 0.0, shard: tuple[int, int] = (0, 1), leg_swap: float = 0.0,
                    clip_seconds: float = 0.0, protocol: int = 1) -> dict:
    """Capture people 0..people-1 (those with ``i % shard[1] == shard[0]``: run n shards side by side, each with
    ``workers=1``, to keep both cores busy through the single-threaded cloth simulation). Resumable: finished
    people are kept; every person is drawn up front (``plan_people``), so a resumed or sharded run makes
    exactly the people of one uninterrupted run."""
    k, n = shard
    if not (n >= 1 and 0 <= k < n):
        raise InvalidInputError(f"shard must be k/n with 0 ≤ k < n, got {k}/{n}")
    out.mkdir(parents=True, exist_ok=True)
    mine = [p for p in plan_people(people, seed, protocol) if p.index % n == k]
    for done, plan in enumerate(mine, 1):
        target = out / plan.name
        if not (target / "dataset.json").is_file():  # resume: finished people are kept
            char = build_character(plan.subject, command)
            # the person's ``frames`` are spread evenly over all of its clips (every k-th 25 fps frame), not
            # the first seconds of the first one: pose variety is what pretraining needs
            theta, spans = sequence_motion(char, plan.clips)
            window = round(clip_seconds * FPS)
            if window > 0 and len(theta) > window:  # one random window (its own generator: the rest is unchanged)
                start = int(np.random.default_rng([seed, plan.index, 2]).integers(len(theta) - window + 1))
                theta, spans = window_motion(theta, spans, start, window)
            if pose_variety > 0 or leg_swap > 0:
                prng = np.random.default_rng()
                prng.bit_generator.state = plan.motion_rng
                donors = [sequence_motion(char, [c])[0] for c in plan.donor_clips]
                clip = theta
                theta = perturb_motion(theta, donors, prng, variety=pose_variety, leg_swap=leg_swap)
                if leg_swap > 0:
                    theta = ground_feet(character_keypoints(char), theta, clip)
            total = len(theta)
            stride = max(1, total // frames)
            cfg = CaptureConfig(subject=plan.subject.name, sequence="generic", motion=plan.clips,
                                frames=min(total, stride * frames), views="0", ego_scale=ego_scale,
                                outdoor=plan.outdoor, seed=plan.capture_seed, workers=workers, hmd=plan.hmd,
                                stride=stride, command=command)
            capture(cfg, target, None, char=char, look=plan.look, lighting=plan.lighting, style=plan.style,
                    motion=(theta, spans))
        if progress:
            progress(done, len(mine))
    finished = sorted(p.name for p in out.glob("person_*") if (p / "dataset.json").is_file())  # every shard's
    index = {"people": finished, "frames_per_person": frames, "seed": seed, "pose_variety": pose_variety,
             **({"leg_swap": leg_swap} if leg_swap > 0 else {}),
             **({"clip_seconds": clip_seconds} if clip_seconds > 0 else {}),
             **({"protocol": protocol} if protocol != 1 else {}), "command": command}
    if len(finished) >= people:  # the index marks a complete set: the last shard to finish writes it
        (out / "generic.json").write_text(json.dumps(index, indent=1))
    return index
