"""The shipped motion-capture library: compact copies of the CMU clips, their index, and the train/test split.

Each clip is one compressed ``.npz`` under ``assets/mocap`` holding the parsed BVH in metres (joint names,
parents, offsets, channel layout, End Sites) and its motion as float32 at 30 fps, with the cgspeed T-pose
(frame 0 of the MotionBuilder-friendly files) kept apart as ``rest_frame``. Nothing here reads
/work/shared at run time; ``import_clips`` (``egoavatar studio import-mocap``) regenerates the library from the original BVH files.
"""

from __future__ import annotations

import json
import math
import shlex
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egoavatar.bvh import Bvh, bvh_rest_positions, read_bvh
from egoavatar.errors import InvalidInputError, NotFoundError
from egoavatar.paths import assets_dir, repo_relative
from egoavatar.studio.retarget import has_calibration_frame

CMU_ACKNOWLEDGMENT = ("The data used in this project was obtained from mocap.cs.cmu.edu. "
                      "The database was created with funding from NSF EIA-0196217.")
CMU_TERMS = ("CMU's terms: the data is free for use in research projects and may be included in commercially-sold "
             "products, but may not be resold directly, even in converted form.")
CMU_UNIT = 0.056444  # CMU ASF length unit in metres
SHIPPED_FPS = 30.0
FORMAT = "egoavatar.mocap"
SCHEMA_VERSION = 1


@dataclass(frozen=True)
class ClipInfo:
    """One clip of the CMU index: where it came from and at what rate it was captured."""

    folder: str  # cgspeed conversion: "cmu_mb" (MotionBuilder-friendly) or "cmu_other"
    subject: int
    description: str  # the CMU index's motion description
    fps: float  # capture rate per the CMU index (overrides a wrong Frame Time in the file)
    scale: float  # file length unit in metres


def _mb(subject: int, description: str) -> ClipInfo:
    return ClipInfo("cmu_mb", subject, description, 120.0, CMU_UNIT)


# The CMU index of the shipped clips. 16_01's file says 30 fps but the index says 120 and its flight phase
# falls at 9.8 m/s² only at 120; 60_01's file says 120 but the index says 60 (its steps then match the dance).
CLIPS: dict[str, ClipInfo] = {
    "01_01": _mb(1, "playground - forward jumps, turn around"),
    "01_02": _mb(1, "playground - climb"),
    "01_03": _mb(1, "playground - climb, hang, swing"),
    "01_06": _mb(1, "playground - climb, sit, dangle legs, descend"),
    "01_08": _mb(1, "playground - climb, sit, dangle legs, rock back, lower self to ground"),
    "01_11": _mb(1, "playground - climb, hang, lean over, jump down"),
    "02_01": _mb(2, "walk"),
    "02_02": _mb(2, "walk"),
    "02_03": _mb(2, "run/jog"),
    "02_04": _mb(2, "jump, balance"),
    "02_05": _mb(2, "punch/strike"),
    "02_06": _mb(2, "bend over, scoop up, rise, lift arm"),
    "02_07": _mb(2, "swordplay"),
    "03_01": _mb(3, "walk on uneven terrain"),
    "03_02": _mb(3, "walk on uneven terrain"),
    "05_01": _mb(5, "walk"),
    "05_02": _mb(5, "dance - expressive arms, pirouette"),
    "05_04": _mb(5, "dance - sideways arabesque, folding arms, bending back"),
    "05_06": _mb(5, "dance - cartwheel-like start, pirouettes, jete"),
    "05_11": _mb(5, "dance - sideways steps, pirouette"),
    "05_17": _mb(5, "dance - coupe dessous, grand jete en tourant"),
    "05_18": _mb(5, "dance - attitude/arabesque, jete en tourant, bending back"),
    "06_01": _mb(6, "walk"),
    "06_02": _mb(6, "basketball - forward dribble"),
    "06_06": _mb(6, "basketball - backward dribble"),
    "06_08": _mb(6, "basketball - sideways dribble"),
    "06_10": _mb(6, "basketball - forward dribble, 90-degree left turns"),
    "06_13": _mb(6, "basketball - low, fast free style dribble, dribble through legs"),
    "06_15": _mb(6, "basketball - dribble, shoot"),
    "07_01": _mb(7, "walk"),
    "07_04": _mb(7, "slow walk"),
    "07_06": _mb(7, "walk"),
    "08_01": _mb(8, "walk"),
    "08_04": _mb(8, "slow walk"),
    "08_11": _mb(8, "slow walk/stride"),
    "09_01": _mb(9, "run"),
    "09_11": _mb(9, "run"),
    "10_04": ClipInfo("cmu_other", 10, "walk", 120.0, 0.01),
    "13_10": ClipInfo("cmu_other", 13, "jump up to grab, reach for, tiptoe", 120.0, 0.01),
    "14_07": ClipInfo("cmu_other", 14, "jump up to grab, reach for, tiptoe", 120.0, 0.01),
    "16_01": ClipInfo("cmu_other", 16, "jump", 120.0, CMU_UNIT),
    "60_01_scaled": ClipInfo("cmu_other", 60, "salsa dance (rescaled by a third party)", 60.0, 1.0),
    # added 2026-12-17 (../shared/mocap README: 52 MotionBuilder-friendly, 8 Daz-friendly)
    "01_04": _mb(1, "playground - climb"),
    "01_05": _mb(1, "playground - climb, go under"),
    "01_07": _mb(1, "playground - climb, sit, dangle legs, jump down"),
    "01_09": _mb(1, "playground - climb, hang, hold self up with arms straight, swing, drop, sit, dangle legs, go under"),
    "01_10": _mb(1, "playground - climb, swing, lean back, drop"),
    "01_12": _mb(1, "playground - climb, pull up, dangle, sit, lower self to ground"),
    "01_13": _mb(1, "playground - climb, go under, jump down"),
    "02_08": _mb(2, "swordplay"),
    "03_03": _mb(3, "walk on uneven terrain"),
    "03_04": _mb(3, "walk on uneven terrain"),
    "05_03": _mb(5, "dance - sideways arabesque, turn step, folding arms"),
    "05_05": _mb(5, "dance - quasi-cou-de-pied, raised leg above hip-height, jete en tourant"),
    "05_07": _mb(5, "dance - small jetes, attitude/arabesque, shifted-axis pirouette, turn"),
    "05_08": _mb(5, "dance - rond de jambe in the air, jete, turn"),
    "05_09": _mb(5, "dance - glissade devant, glissade derriere, attitude/arabesque"),
    "05_10": _mb(5, "dance - glissade devant, glissade derriere, attitude/arabesque"),
    "05_12": _mb(5, "dance - arms held high, pointe tendue a terre, upper body rotation"),
    "05_14": _mb(5, "dance - retire derriere, attitude/arabesque"),
    "05_15": _mb(5, "dance - retire derriere, attitude/arabesque"),
    "05_16": _mb(5, "dance - coupe dessous, jete en tourant"),
    "05_19": _mb(5, "dance - attitude/arabesque, jete en tourant, bending back"),
    "05_20": _mb(5, "dance - attitude/arabesque, jete en tourant, bending back"),
    "06_03": _mb(6, "basketball - forward dribble"),
    "06_04": _mb(6, "basketball - forward dribble"),
    "06_05": _mb(6, "basketball - forward dribble"),
    "06_07": _mb(6, "basketball - backward dribble"),
    "06_09": _mb(6, "basketball - sideways dribble"),
    "06_11": _mb(6, "basketball - forward dribble, 90-degree right turns"),
    "06_12": _mb(6, "basketball - forward dribble, 90-degree right turns, crossover dribble"),
    "07_02": _mb(7, "walk"),
    "07_03": _mb(7, "walk"),
    "07_05": _mb(7, "slow walk"),
    "07_07": _mb(7, "walk"),
    "07_08": _mb(7, "walk"),
    "07_09": _mb(7, "walk"),
    "07_10": _mb(7, "walk"),
    "07_11": _mb(7, "walk"),
    "08_02": _mb(8, "walk"),
    "08_03": _mb(8, "walk"),
    "08_05": _mb(8, "walk/stride"),
    "08_06": _mb(8, "walk"),
    "08_08": _mb(8, "walk"),
    "08_09": _mb(8, "walk"),
    "08_10": _mb(8, "walk"),
    "09_02": _mb(9, "run"),
    "09_03": _mb(9, "run"),
    "09_04": _mb(9, "run"),
    "09_06": _mb(9, "run"),
    "09_07": _mb(9, "run"),
    "09_08": _mb(9, "run"),
    "09_09": _mb(9, "run"),
    "09_10": _mb(9, "run"),
    "12_02": ClipInfo("cmu_other", 12, "walk", 120.0, 0.01),
    "12_03": ClipInfo("cmu_other", 12, "walk", 120.0, 0.01),
    "13_13": ClipInfo("cmu_other", 13, "forward jump", 120.0, 0.01),
    "13_32": ClipInfo("cmu_other", 13, "forward jump", 120.0, 0.01),
    "13_40": ClipInfo("cmu_other", 13, "jump", 120.0, 0.01),
    "13_41": ClipInfo("cmu_other", 13, "jump", 120.0, 0.01),
    "13_42": ClipInfo("cmu_other", 13, "jump", 120.0, 0.01),
    "14_08": ClipInfo("cmu_other", 14, "jump up to grab, reach for, tiptoe", 120.0, 0.01),
}

_SPLIT: dict[str, list[str]] = {
    # test sequences recorded with the head-mounted device
    "test_hmd": ["02_02", "05_11", "06_15", "02_06"],
    # training sequences without / with the head-mounted device
    "train_nohmd": ["02_01", "02_05", "05_02", "06_02", "07_01", "02_07", "09_01"],
    "train_hmd": ["05_01", "02_03", "05_04", "06_06", "08_01", "02_04", "06_10"],
}
# | sequence      | clips                                                  | use                                   |
# |---------------|--------------------------------------------------------|---------------------------------------|
# | test_hmd      | 02_02 walk, 05_11 dance sideways steps + pirouette,    | evaluation (with HMD)                 |
# |               | 06_15 dribble + shoot, 02_06 bend over, scoop, lift arm |                                       |
# | train_nohmd   | 02_01, 02_05, 05_02, 06_02, 07_01, 02_07, 09_01        | avatar training, studio without HMD   |
# | train_hmd     | 05_01, 02_03, 05_04, 06_06, 08_01, 02_04, 06_10        | avatar/detector training, with HMD    |
# | generic       | the 24 other clips of the first library (frozen, so    | pose-detector pretraining pool        |
# |               | protocol 1's captures stay reproducible)               |                                       |
SEQUENCES: dict[str, list[str]] = {
    **_SPLIT,
    "generic": ["01_01", "01_02", "01_03", "01_06", "01_08", "01_11", "03_01", "03_02", "05_06", "05_17", "05_18",
                "06_01", "06_08", "06_13", "07_04", "07_06", "08_04", "08_11", "09_11", "10_04", "13_10", "14_07",
                "16_01", "60_01_scaled"],
}

# Protocol 2's test motions (docs/STUDIO.md): 17 clips, 4,589 frames at 25 fps, from the training categories
# (walk, uneven terrain, run, jump, dance, basketball, swordplay, playground, bend-and-scoop), protocol 1's four
# test clips among them. They are in no training sequence and no generic pool of either protocol, and the
# motion prior never sees them.
PROTOCOL2_TEST: list[str] = ["02_02", "02_06", "05_11", "06_15", "01_13", "02_08", "03_04", "05_07", "05_12", "06_07",
                             "06_12", "07_08", "08_06", "09_06", "12_03", "13_42", "14_08"]
# The motion prior's own split of the rest. ``prior_val``: captured with the headset and run through the
# detectors for model selection, never trained on. ``prior_pairs``: captured the same way; the detectors' real
# errors on them are the prior's corruption model.
PRIOR_SPLIT: dict[str, list[str]] = {
    "prior_val": ["07_09", "08_09", "09_07", "05_14", "06_11", "13_41", "05_09"],
    "prior_pairs": ["07_10", "08_10", "09_08", "05_15", "06_09", "13_40", "05_16", "06_03", "12_02", "05_10", "13_13"],
}


PROTOCOLS = (1, 2)


def all_test_clips() -> set[str]:
    """Every clip that some protocol tests on (never trained on by anything)."""
    return set(_SPLIT["test_hmd"]) | set(PROTOCOL2_TEST)


def prior_training_clips() -> list[str]:
    """The clips the motion prior trains on: the library without any test clip and without ``prior_val``."""
    held = all_test_clips() | set(PRIOR_SPLIT["prior_val"])
    return [c for c in CLIPS if c not in held]


def protocol2_training_clips() -> list[str]:
    """Protocol 2's training motions: the library without any test clip and without the motion prior's own split
    (so the prior's detector errors and its validation stay on motions no detector trained on)."""
    held = all_test_clips() | {c for clips in PRIOR_SPLIT.values() for c in clips}
    return [c for c in CLIPS if c not in held]


def protocol_sequences(protocol: int = 1) -> dict[str, list[str]]:
    """Every sequence of one protocol (docs/STUDIO.md) -> its clip names. Protocol 1 is frozen (earlier figures
    stay comparable); protocol 2 trains on the whole library but its test and the prior's clips: the subject
    with the headset (``train_hmd``) and without it (``train_nohmd``) do the same training motions, and the
    generic pretraining pool is the same set of clips."""
    if protocol == 1:
        return {**SEQUENCES, **PRIOR_SPLIT}
    if protocol == 2:
        train = protocol2_training_clips()
        return {"test_hmd": list(PROTOCOL2_TEST), "train_hmd": train, "train_nohmd": train, "generic": train,
                **PRIOR_SPLIT}
    raise InvalidInputError(f"unknown protocol {protocol}; known: {', '.join(map(str, PROTOCOLS))}")


def sequence_clips(sequence: str, protocol: int = 1) -> list[str]:
    """The clip names of one sequence (test_hmd, train_nohmd, train_hmd, generic, prior_pairs, prior_val)."""
    known = protocol_sequences(protocol)
    try:
        return list(known[sequence])
    except KeyError:
        raise NotFoundError(f"unknown sequence {sequence!r}; known: {', '.join(known)}") from None


def mocap_dir() -> Path:
    """Where the shipped clips live (assets/mocap, or under EGOAVATAR_ASSETS)."""
    return assets_dir() / "mocap"


# ----------------------------------------------------------------------------------------- units
_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "CMU": CMU_UNIT}


def guess_scale(bvh: Bvh) -> float:
    """The length unit (metres per file unit) that makes the rest skeleton's largest extent closest to 1.7 m."""
    joints, ends = bvh_rest_positions(bvh)
    pts = np.concatenate([joints, *(e[None] for e in ends.values())])
    extent = float((pts.max(axis=0) - pts.min(axis=0)).max())
    if extent <= 0:
        raise InvalidInputError(f"{bvh.source}: the rest skeleton has no extent; pass a scale")
    return min(_UNITS.values(), key=lambda s: abs(math.log(extent * s / 1.7)))


# ----------------------------------------------------------------------------------------- import / load
def _subsample_step(fps: float, target: float = SHIPPED_FPS) -> int:
    ratio = fps / target
    return max(1, round(ratio)) if abs(ratio - round(ratio)) < 1e-3 else 1


def _clip_name(path: Path) -> str:
    return path.stem


def compact_clip(path: str | Path, info: ClipInfo | None = None) -> Bvh:
    """A source .bvh -> the shipped form: metres, the calibration frame split off, 30 fps (integer stride)."""
    path = Path(path)
    raw = read_bvh(path)
    scale = info.scale if info is not None else guess_scale(raw)
    bvh = read_bvh(path, scale=scale)
    file_fps = bvh.fps
    fps = info.fps if info is not None else file_fps
    rest = None
    motion = bvh.motion
    if has_calibration_frame(bvh):
        rest, motion = motion[0].copy(), motion[1:]
    step = _subsample_step(fps)
    motion = motion[::step]
    meta = {
        "name": _clip_name(path), "source_file": f"{path.parent.name}/{path.name}",
        "source_fps": fps, "file_fps": round(file_fps, 6), "source_frames": raw.num_frames,
        "subsample": step, "scale_m_per_unit": scale, "calibration_frame": rest is not None,
        "description": info.description if info else "", "cmu_subject": info.subject if info else None,
    }
    out = bvh.replace_motion(motion.astype(np.float32).astype(np.float64), frame_time=step / fps)
    out.rest_frame = None if rest is None else rest.astype(np.float32).astype(np.float64)
    out.meta = meta
    out.source = str(path)
    return out


def save_clip(bvh: Bvh, path: str | Path) -> Path:
    """Write a Bvh as a compressed .npz (float32 motion)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ends = sorted(bvh.end_sites)
    arrays = {
        "names": np.array(bvh.names), "parents": np.array(bvh.parents, dtype=np.int32),
        "offsets": bvh.offsets.astype(np.float32), "channels": np.array([" ".join(c) for c in bvh.channels]),
        "motion": bvh.motion.astype(np.float32), "frame_time": np.float64(bvh.frame_time),
        "end_joints": np.array(ends, dtype=np.int32),
        "end_offsets": np.array([bvh.end_sites[j] for j in ends], dtype=np.float32).reshape(-1, 3),
        "meta": np.array(json.dumps({"format": FORMAT, "schema_version": SCHEMA_VERSION, **bvh.meta})),
    }
    if bvh.rest_frame is not None:
        arrays["rest_frame"] = bvh.rest_frame.astype(np.float32)
    # a zip with fixed timestamps, so that regenerating unchanged clips gives identical bytes
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w") as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)
    return path


def _load_npz(path: Path) -> Bvh:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InvalidInputError(f"{path}: not a readable mocap .npz (truncated or corrupt?): {exc}") from None
    try:
        meta = json.loads(str(data["meta"]))
        if meta.get("format") != FORMAT or int(meta.get("schema_version", 0)) > SCHEMA_VERSION:
            raise InvalidInputError(f"{path}: not an egoavatar mocap clip of schema <= {SCHEMA_VERSION}")
        ends = {int(j): off.astype(np.float64) for j, off in zip(data["end_joints"], data["end_offsets"], strict=True)}
        return Bvh(
            [str(n) for n in data["names"]], [int(p) for p in data["parents"]], data["offsets"],
            [tuple(str(c).split()) for c in data["channels"]], data["motion"], float(data["frame_time"]), ends,
            data.get("rest_frame"), str(path), {k: v for k, v in meta.items() if k not in ("format", "schema_version")},
        )
    except KeyError as exc:
        raise InvalidInputError(f"{path}: mocap clip lacks the array {exc}") from None


def shipped_clips() -> list[str]:
    """Names of the clips present under assets/mocap."""
    return sorted(p.stem for p in mocap_dir().glob("*.npz"))


def load_clip(name_or_path: str | Path, scale: float | None = None) -> Bvh:
    """A shipped clip by name ("02_01"), or any .npz / .bvh path (a .bvh is read with ``scale``, else a guess)."""
    p = Path(name_or_path)
    if p.suffix.lower() == ".bvh":
        if not p.is_file():
            raise NotFoundError(f"no BVH file {p}")
        bvh = read_bvh(p)
        return read_bvh(p, scale=scale if scale is not None else guess_scale(bvh))
    if p.suffix.lower() == ".npz":
        if not p.is_file():
            raise NotFoundError(f"no mocap clip {p}")
        return _load_npz(p)
    path = mocap_dir() / f"{name_or_path}.npz"
    if not path.is_file():
        known = shipped_clips()
        raise NotFoundError(f"unknown mocap clip {str(name_or_path)!r}; shipped: {', '.join(known) or 'none'} "
                            f"(in {mocap_dir()})")
    return _load_npz(path)


def _collect(src: str | Path | list[str | Path]) -> list[Path]:
    items = [src] if isinstance(src, str | Path) else list(src)
    files: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            files.extend(sorted(p.glob("*.bvh")))
        elif p.is_file():
            files.append(p)
        else:
            raise NotFoundError(f"no BVH file or folder {p}")
    if not files:
        raise NotFoundError(f"no .bvh files in {', '.join(map(str, items))}")
    return files


def import_clips(
    src_dir_or_files: str | Path | list[str | Path], out_dir: str | Path | None = None, command: str | None = None,
) -> list[Path]:
    """Write one compressed .npz per source BVH and the library's README (acknowledgment, clip table, command)."""
    out = Path(out_dir) if out_dir is not None else mocap_dir()
    rows = []
    written = []
    for path in _collect(src_dir_or_files):
        name = _clip_name(path)
        clip = compact_clip(path, CLIPS.get(name))
        written.append(save_clip(clip, out / f"{name}.npz"))
        rows.append(clip)
    sources = src_dir_or_files if isinstance(src_dir_or_files, list) else [src_dir_or_files]
    cmd = command or ("egoavatar studio import-mocap " + " ".join(shlex.quote(repo_relative(s)) for s in sources)
                      + f" --out {shlex.quote(repo_relative(out))}")
    (out / "README.md").write_text(_readme(rows, cmd))
    return written


def _sequence_of(name: str) -> str:
    """The README's sequence column: protocol 1's sequence, else protocol 2's test or the prior's split."""
    named = {**SEQUENCES, "test (protocol 2)": PROTOCOL2_TEST, **PRIOR_SPLIT}
    return next((s for s, clips in named.items() if name in clips), "")


def _readme(clips: list[Bvh], command: str) -> str:
    lines = [
        "# Motion capture clips (CMU Graphics Lab Motion Capture Database)",
        "",
        CMU_ACKNOWLEDGMENT,
        "",
        f"Clips from mocap.cs.cmu.edu in the BVH conversions published by Bruce Hahne (cgspeed). {CMU_TERMS}",
        "",
        "Each `.npz` is one parsed BVH (`egoavatar.studio.mocap.load_clip(name)` returns it): joint names, "
        "parents, offsets and End Sites in metres, the channel layout, and the motion as float32 (positions "
        "in metres, rotations in degrees) at 30 fps, subsampled by an integer stride from the capture rate of "
        "the CMU index. The cgspeed T-pose added as frame 0 of the MotionBuilder-friendly files is kept "
        "apart as `rest_frame`. The train/test split is `egoavatar.studio.mocap.SEQUENCES`.",
        "",
        "Regenerated with:",
        "",
        "```",
        command,
        "```",
        "",
        "| clip | source file | CMU subject | motion (CMU index) | sequence | source fps | shipped fps | frames "
        "| seconds | T-pose frame |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in clips:
        m = c.meta
        note = "" if abs(m["source_fps"] - m["file_fps"]) < 1e-3 else f" (file says {m['file_fps']:.0f})"
        lines.append(f"| {m['name']} | {m['source_file']} | {m['cmu_subject'] or ''} | {m['description']} | "
                     f"{_sequence_of(m['name'])} | {m['source_fps']:.0f}{note} | {c.fps:.0f} | {c.num_frames} | "
                     f"{c.duration:.2f} | {'yes' if m['calibration_frame'] else 'no'} |")
    return "\n".join(lines) + "\n"
