"""BVH motion files: a reader for any well-formed file, forward kinematics, and an exporter for our skeleton.

How the format is read here: OFFSETs and position channels are in file units, multiplied by ``scale``
to give metres; rotation channels are degrees, composed intrinsically in the order listed (channels
``Zrotation Xrotation Yrotation`` mean R = Rz·Rx·Ry, the Biovision convention); a joint's translation
in its parent's frame is its OFFSET plus its position channels, if it has any; a joint's global
transform is its parent's global transform times [R, translation]. The all-zero channel values are
the file's rest pose.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import roma
import torch
from torch import Tensor

from egoavatar.character import kinematics as K
from egoavatar.character import skeleton as S
from egoavatar.errors import InvalidInputError

if TYPE_CHECKING:
    from egoavatar.character.model import Character

ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
_CANONICAL = {c.lower(): c for c in ROTATION_CHANNELS + POSITION_CHANNELS}
_FRAMES_RE = re.compile(r"^\s*frames\s*:\s*(\S+)\s*$", re.IGNORECASE)
_FRAME_TIME_RE = re.compile(r"^\s*frame\s+time\s*:\s*(\S+)\s*$", re.IGNORECASE)


@dataclass
class Bvh:
    """A parsed BVH file: joints in file order (parents before children) and their motion."""

    names: list[str]  # [J]
    parents: list[int]  # [J], -1 for a root
    offsets: np.ndarray  # [J, 3] float64 metres, each joint's rest offset in its parent's frame
    channels: list[tuple[str, ...]]  # [J] channel names of each joint in file order (canonical spelling)
    motion: np.ndarray  # [T, C] float64; positions in metres, rotations in degrees
    frame_time: float  # seconds per frame
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)  # joint -> its End Site offset [3] (metres)
    rest_frame: np.ndarray | None = None  # [C] a calibration frame split off the motion (the CMU T-pose)
    source: str = "<memory>"
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        J = len(self.names)
        self.offsets = np.asarray(self.offsets, dtype=np.float64).reshape(J, 3)
        self.motion = np.asarray(self.motion, dtype=np.float64)
        C = sum(len(c) for c in self.channels)
        problems = []
        if len(self.parents) != J or len(self.channels) != J:
            problems.append(f"{J} names but {len(self.parents)} parents and {len(self.channels)} channel lists")
        if any(not -1 <= p < j for j, p in enumerate(self.parents)):
            problems.append("parents must precede their children")
        if self.motion.ndim != 2 or self.motion.shape[1] != C:
            problems.append(f"motion has shape {tuple(self.motion.shape)}, expected [T, {C}]")
        if self.rest_frame is not None:
            self.rest_frame = np.asarray(self.rest_frame, dtype=np.float64)
            if self.rest_frame.shape != (C,):
                problems.append(f"rest_frame has shape {tuple(self.rest_frame.shape)}, expected [{C}]")
        if not (math.isfinite(self.frame_time) and self.frame_time > 0):
            problems.append(f"frame time {self.frame_time} must be a positive number of seconds")
        bad = [c for cs in self.channels for c in cs if c not in _CANONICAL.values()]
        if bad:
            problems.append(f"unknown channel names {sorted(set(bad))}")
        if problems:
            raise InvalidInputError(f"{self.source}: invalid BVH data: " + "; ".join(problems))

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def num_channels(self) -> int:
        return int(self.motion.shape[1])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def duration(self) -> float:
        """Seconds covered by the frames (each frame lasts one frame time)."""
        return self.num_frames * self.frame_time

    def channel_starts(self) -> list[int]:
        """-> [J] the motion column of each joint's first channel."""
        starts, k = [], 0
        for cs in self.channels:
            starts.append(k)
            k += len(cs)
        return starts

    def joint(self, name: str) -> int:
        """Index of a joint by exact name."""
        try:
            return self.names.index(name)
        except ValueError:
            raise InvalidInputError(f"{self.source}: no joint {name!r}; joints: {', '.join(self.names)}") from None

    def replace_motion(self, motion: np.ndarray, frame_time: float | None = None) -> Bvh:
        """A copy with other frames [T, C] (and optionally another frame time)."""
        return Bvh(list(self.names), list(self.parents), self.offsets.copy(), list(self.channels),
                   np.asarray(motion, dtype=np.float64), self.frame_time if frame_time is None else frame_time,
                   {k: v.copy() for k, v in self.end_sites.items()},
                   None if self.rest_frame is None else self.rest_frame.copy(), self.source, dict(self.meta))


# ----------------------------------------------------------------------------------------- reading
class _Tokens:
    """The hierarchy section as (token, line) pairs, with helpers that raise errors naming the line."""

    def __init__(self, lines: list[str], first_line: int, source: str):
        self.toks: list[tuple[str, int]] = []
        for i, line in enumerate(lines):
            self.toks.extend((t, first_line + i) for t in line.split())
        self.i = 0
        self.source = source
        self.end_line = first_line + len(lines)

    def error(self, line: int, problem: str) -> InvalidInputError:
        return InvalidInputError(f"{self.source}:{line}: {problem}")

    def peek(self) -> tuple[str, int] | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def take(self, what: str) -> tuple[str, int]:
        if self.i >= len(self.toks):
            raise self.error(self.end_line, f"file ends where {what} was expected (truncated file?)")
        tok = self.toks[self.i]
        self.i += 1
        return tok

    def expect(self, word: str) -> int:
        tok, line = self.take(f"{word!r}")
        if tok.lower() != word.lower():
            raise self.error(line, f"expected {word!r}, found {tok!r}")
        return line

    def rest_of_line(self, line: int) -> list[str]:
        out = []
        while self.i < len(self.toks) and self.toks[self.i][1] == line and self.toks[self.i][0] != "{":
            out.append(self.toks[self.i][0])
            self.i += 1
        return out

    def number(self, what: str) -> float:
        tok, line = self.take(what)
        try:
            value = float(tok)
        except ValueError:
            raise self.error(line, f"bad number {tok!r} in {what}") from None
        if not math.isfinite(value):
            raise self.error(line, f"non-finite {what} {tok!r}")
        return value


class _Hierarchy:
    def __init__(self, toks: _Tokens):
        self.t = toks
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[list[float]] = []
        self.channels: list[tuple[str, ...]] = []
        self.end_sites: dict[int, np.ndarray] = {}

    def parse(self) -> None:
        t = self.t
        first = t.peek()
        if first is None or first[0].upper() != "HIERARCHY":
            raise t.error(first[1] if first else 1, "missing HIERARCHY keyword at the start of the file")
        t.take("HIERARCHY")
        while (tok := t.peek()) is not None and tok[0].upper() == "ROOT":
            t.take("ROOT")
            self.joint(-1, tok[1], "ROOT")
        tok = t.peek()
        if not self.names:
            raise t.error(tok[1] if tok else t.end_line, "no ROOT joint after HIERARCHY")
        if tok is not None:
            if tok[0].lower().startswith("frames"):
                raise t.error(tok[1], "missing MOTION keyword before the frame count")
            problem = "unbalanced braces: '}' closes nothing" if tok[0] == "}" else f"unexpected {tok[0]!r}"
            raise t.error(tok[1], f"{problem} (expected ROOT or MOTION)")

    def joint(self, parent: int, line: int, keyword: str) -> None:
        t = self.t
        name = " ".join(t.rest_of_line(line))
        if not name:
            raise t.error(line, f"{keyword} without a name")
        if name in self.names:
            raise t.error(line, f"duplicate joint name {name!r}")
        j = len(self.names)
        self.names.append(name)
        self.parents.append(parent)
        self.offsets.append([])
        self.channels.append(())
        t.expect("{")
        while True:
            tok = t.peek()
            if tok is None:
                raise t.error(t.end_line, f"unbalanced braces: joint {name!r} opened at line {line} is never "
                                          "closed (missing '}' or truncated file)")
            word, wline = t.take("a keyword")
            key = word.upper()
            if word == "}":
                break
            if key == "OFFSET":
                if self.offsets[j]:
                    raise t.error(wline, f"joint {name!r} has a second OFFSET")
                self.offsets[j] = [t.number(f"OFFSET of {name!r}") for _ in range(3)]
            elif key == "CHANNELS":
                if self.channels[j]:
                    raise t.error(wline, f"joint {name!r} has a second CHANNELS line")
                n_tok, n_line = t.take("a channel count")
                if not n_tok.isdigit():
                    raise t.error(n_line, f"bad channel count {n_tok!r} for joint {name!r}")
                chans = []
                for _ in range(int(n_tok)):
                    c, c_line = t.take(f"a channel name of {name!r}")
                    if c.lower() not in _CANONICAL:
                        raise t.error(c_line, f"joint {name!r} declares {n_tok} channels but {c!r} is not a "
                                              f"channel name (one of {', '.join(_CANONICAL.values())})")
                    chans.append(_CANONICAL[c.lower()])
                if len(set(chans)) != len(chans):
                    raise t.error(n_line, f"joint {name!r} repeats a channel: {' '.join(chans)}")
                self.channels[j] = tuple(chans)
            elif key == "JOINT":
                self.joint(j, wline, "JOINT")
            elif key == "END":
                t.expect("Site")
                if j in self.end_sites:
                    raise t.error(wline, f"joint {name!r} has a second End Site")
                t.expect("{")
                t.expect("OFFSET")
                self.end_sites[j] = np.array([t.number(f"End Site OFFSET of {name!r}") for _ in range(3)])
                t.expect("}")
            else:
                raise t.error(wline, f"unexpected {word!r} inside joint {name!r}")
        if not self.offsets[j]:
            raise t.error(line, f"joint {name!r} has no OFFSET")


def parse_bvh(text: str, scale: float = 1.0, source: str = "<string>") -> Bvh:
    """BVH text -> Bvh, lengths multiplied by ``scale`` (e.g. 0.01 for centimetres)."""
    if not (math.isfinite(scale) and scale > 0):
        raise InvalidInputError(f"{source}: scale must be a positive number, got {scale}")
    lines = text.lstrip("\ufeff").splitlines()
    motion_at = next((i for i, ln in enumerate(lines) if ln.split()[:1] and ln.split()[0].upper() == "MOTION"), None)
    header = _Hierarchy(_Tokens(lines[:motion_at], 1, source))
    header.parse()
    if motion_at is None:
        raise InvalidInputError(f"{source}:{len(lines)}: no MOTION section after the hierarchy (truncated file?)")
    n_channels = sum(len(c) for c in header.channels)

    rest = [(i + 1, ln) for i, ln in enumerate(lines) if i > motion_at and ln.strip()]

    def header_value(k: int, pattern: re.Pattern[str], what: str) -> str:
        if k >= len(rest):
            raise InvalidInputError(f"{source}:{len(lines)}: missing '{what}' line after MOTION (truncated file?)")
        m = pattern.match(rest[k][1])
        if m is None:
            raise InvalidInputError(f"{source}:{rest[k][0]}: expected '{what} <value>', found {rest[k][1].strip()!r}")
        return m.group(1)

    frames_tok = header_value(0, _FRAMES_RE, "Frames:")
    if not frames_tok.isdigit():
        raise InvalidInputError(f"{source}:{rest[0][0]}: bad frame count {frames_tok!r}")
    n_frames = int(frames_tok)
    ft_tok = header_value(1, _FRAME_TIME_RE, "Frame Time:")
    try:
        frame_time = float(ft_tok)
    except ValueError:
        raise InvalidInputError(f"{source}:{rest[1][0]}: bad frame time {ft_tok!r}") from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise InvalidInputError(f"{source}:{rest[1][0]}: frame time must be positive, got {ft_tok!r}")

    rows = rest[2:]
    if len(rows) < n_frames:
        raise InvalidInputError(f"{source}:{len(lines)}: the file declares {n_frames} frames but only "
                                f"{len(rows)} follow (truncated file?)")
    if len(rows) > n_frames:
        raise InvalidInputError(f"{source}:{rows[n_frames][0]}: the file declares {n_frames} frames but "
                                f"{len(rows)} frame lines follow")
    split = [ln.split() for _, ln in rows]
    for (line_no, _), vals in zip(rows, split, strict=True):
        if len(vals) != n_channels:
            raise InvalidInputError(f"{source}:{line_no}: frame has {len(vals)} values, the hierarchy declares "
                                    f"{n_channels} channels")
    try:
        motion = np.array([v for vals in split for v in vals], dtype=np.float64).reshape(n_frames, n_channels)
    except ValueError:
        for (line_no, _), vals in zip(rows, split, strict=True):
            for v in vals:
                try:
                    float(v)
                except ValueError:
                    raise InvalidInputError(f"{source}:{line_no}: bad number {v!r} in the motion data") from None
        raise
    finite = np.isfinite(motion).all(axis=1)
    if not finite.all():
        k = int(np.argmin(finite))
        raise InvalidInputError(f"{source}:{rows[k][0]}: non-finite value in the motion data")

    offsets = np.array(header.offsets, dtype=np.float64) * scale
    bvh = Bvh(header.names, header.parents, offsets, header.channels, motion, frame_time,
              {k: v * scale for k, v in header.end_sites.items()}, source=source,
              meta={"scale": scale, "file_fps": 1.0 / frame_time})
    bvh.motion[:, position_columns(bvh)] *= scale
    return bvh


def read_bvh(path: str | Path, scale: float = 1.0) -> Bvh:
    """Read a .bvh file (any channel order, CRLF or LF, tabs or spaces); lengths × ``scale`` give metres."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot read BVH file: {exc}") from None
    return parse_bvh(text, scale=scale, source=str(path))


def position_columns(bvh: Bvh) -> np.ndarray:
    """-> [P] motion columns that hold positions."""
    cols = [s + k for s, cs in zip(bvh.channel_starts(), bvh.channels, strict=True)
            for k, c in enumerate(cs) if c in POSITION_CHANNELS]
    return np.array(cols, dtype=np.int64)


# ----------------------------------------------------------------------------------------- kinematics
def _layout(bvh: Bvh) -> list[tuple[list[int], str, list[int]]]:
    """Per joint: (rotation columns, intrinsic axis string, position column of x/y/z or -1)."""
    out = []
    for start, cs in zip(bvh.channel_starts(), bvh.channels, strict=True):
        rot_cols = [start + k for k, c in enumerate(cs) if c in ROTATION_CHANNELS]
        axes = "".join(c[0] for c in cs if c in ROTATION_CHANNELS)
        pos = [-1, -1, -1]
        for k, c in enumerate(cs):
            if c in POSITION_CHANNELS:
                pos["XYZ".index(c[0])] = start + k
        out.append((rot_cols, axes, pos))
    return out


def bvh_local(
    bvh: Bvh, motion: np.ndarray | None = None,  # [T, C], default bvh.motion
) -> tuple[Tensor, Tensor]:  # [T, J, 3, 3] local rotations, [T, J, 3] local translations (float64)
    """Each joint's rotation and translation relative to its parent, per frame."""
    m = torch.as_tensor(bvh.motion if motion is None else motion, dtype=torch.float64)
    T, J = m.shape[0], bvh.num_joints
    R = torch.eye(3, dtype=torch.float64).repeat(T, J, 1, 1)
    t = torch.as_tensor(bvh.offsets, dtype=torch.float64).repeat(T, 1, 1)
    for j, (rot_cols, axes, pos) in enumerate(_layout(bvh)):
        if axes:
            R[:, j] = roma.euler_to_rotmat(axes, m[:, rot_cols], degrees=True).reshape(T, 3, 3)
        for a, col in enumerate(pos):
            if col >= 0:
                t[:, j, a] = t[:, j, a] + m[:, col]
    return R, t


def bvh_global(
    bvh: Bvh, motion: np.ndarray | None = None,  # [T, C], default bvh.motion
) -> tuple[Tensor, Tensor]:  # rotations [T, J, 3, 3], positions [T, J, 3] in the file's world frame (float64)
    """Forward kinematics of every frame (vectorised over frames)."""
    R_local, t_local = bvh_local(bvh, motion)
    rots: list[Tensor] = []
    pos: list[Tensor] = []
    for j, p in enumerate(bvh.parents):
        if p < 0:
            rots.append(R_local[:, j])
            pos.append(t_local[:, j])
        else:
            rots.append(rots[p] @ R_local[:, j])
            pos.append(pos[p] + (rots[p] @ t_local[:, j].unsqueeze(-1)).squeeze(-1))
    return torch.stack(rots, dim=1), torch.stack(pos, dim=1)


def bvh_rest_positions(
    bvh: Bvh, frame: np.ndarray | None = None,  # [C] channel values of the pose, default all zero (the rest pose)
) -> tuple[np.ndarray, dict[int, np.ndarray]]:  # joints [J, 3], End Sites {joint: [3]} (metres)
    """Joint and End Site positions of one pose, by default the all-zero rest pose."""
    row = np.zeros((1, bvh.num_channels)) if frame is None else np.asarray(frame, dtype=np.float64)[None]
    R, pos = bvh_global(bvh, row)
    joints = pos[0].numpy()
    return joints, {j: joints[j] + R[0, j].numpy() @ off for j, off in bvh.end_sites.items()}


# ----------------------------------------------------------------------------------------- writing
def format_bvh(bvh: Bvh, precision: int = 6) -> str:
    """Bvh -> BVH text (tabs, LF); lengths are written in metres."""
    children: dict[int, list[int]] = {j: [] for j in range(bvh.num_joints)}
    for j, p in enumerate(bvh.parents):
        if p >= 0:
            children[p].append(j)
    out = ["HIERARCHY"]

    def vec(v: np.ndarray) -> str:
        return " ".join(f"{float(x):.{precision}f}" for x in v)

    def emit(j: int, depth: int) -> None:
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if bvh.parents[j] < 0 else 'JOINT'} {bvh.names[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {vec(bvh.offsets[j])}")
        out.append(f"{ind}\tCHANNELS {len(bvh.channels[j])} {' '.join(bvh.channels[j])}".rstrip())
        for c in children[j]:
            emit(c, depth + 1)
        if j in bvh.end_sites:
            out.extend([f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {vec(bvh.end_sites[j])}", f"{ind}\t}}"])
        out.append(f"{ind}}}")

    for j, p in enumerate(bvh.parents):
        if p < 0:
            emit(j, 0)
    out += ["MOTION", f"Frames: {bvh.num_frames}", f"Frame Time: {bvh.frame_time:.8f}"]
    out += [" ".join(f"{x:.{precision}f}" for x in row) for row in bvh.motion.tolist()]
    return "\n".join(out) + "\n"


def save_bvh(bvh: Bvh, path: str | Path, precision: int = 6) -> Path:
    """Write a Bvh to ``path`` (creating folders)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(format_bvh(bvh, precision))
    return path


ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")


def character_bvh(
    char: Character, theta: Tensor, fps: float,  # θ [T, 54]
) -> Bvh:
    """Our skeleton's motion as a Bvh: 24 joints at their rest offsets, root XYZ position + ZXY Euler, others ZXY."""
    # The root's OFFSET is zero and its position channels hold the absolute root centre, so readers that add
    # OFFSET to position channels and readers that replace it agree; all-zero channels are our rest pose.
    theta = torch.as_tensor(theta)
    if theta.ndim != 2 or theta.shape[1] != S.NUM_DOF:
        raise InvalidInputError(f"theta must be [T, {S.NUM_DOF}], got {tuple(theta.shape)}")
    if not torch.isfinite(theta).all():
        raise InvalidInputError("theta contains non-finite values")
    if not (math.isfinite(fps) and fps > 0):
        raise InvalidInputError(f"fps must be positive, got {fps}")
    theta = theta.detach().to(torch.float64).cpu()
    centers = char.joint_centers.to(torch.float64)
    parents = char.joint_parents.tolist()
    R_local = K.local_joint_rotations(theta, char.joint_frames.to(torch.float64),
                                      torch.as_tensor(S.joint_dof_slots()), torch.as_tensor(S.joint_dof_axes()))
    R_local[:, 0] = roma.rotvec_to_rotmat(theta[:, 3:6])
    # channel order Z, X, Y = intrinsic "ZXY"
    euler = roma.rotmat_to_euler("ZXY", R_local, degrees=True)  # [T, J, 3]
    root_pos = centers[0] + theta[:, 0:3]
    motion = torch.cat([root_pos, euler.reshape(theta.shape[0], -1)], dim=1)
    offsets = torch.stack([centers[j] - centers[p] if p >= 0 else torch.zeros(3, dtype=torch.float64)
                           for j, p in enumerate(parents)])
    ends = {j: tip - centers[j].numpy() for j, tip in character_end_sites(char).items()}
    return Bvh(list(S.JOINT_NAMES), parents, offsets.numpy(), [ROOT_CHANNELS] + [JOINT_CHANNELS] * (len(parents) - 1),
               motion.numpy(), 1.0 / fps, ends, source=f"egoavatar:{char.subject}", meta={"scale": 1.0})


def character_end_sites(char: Character) -> dict[int, np.ndarray]:
    """Our leaf joints' rest tips {joint: [3]}: wrist -> middle-finger root, toes -> toe tip on the floor, head -> top."""
    centers = char.joint_centers.double().numpy()
    verts = char.template.vertices.double().numpy()
    parts = char.template.parts.numpy()
    kp = char.keypoint_rest.double().numpy()
    floor = float(verts[:, 1].min())
    ends: dict[int, np.ndarray] = {}
    for side in ("left", "right"):
        ends[S.JOINT_NAMES.index(f"{side}_wrist")] = kp[S.KEYPOINT_NAMES.index(f"{side}_middle_root")]
        toes = S.JOINT_NAMES.index(f"{side}_toes")
        foot = verts[parts == S.PARTS.index(f"{side}_foot")]
        front = float(foot[:, 2].max()) if len(foot) else centers[toes, 2] + 0.05
        ends[toes] = np.array([centers[toes, 0], floor, front])
    head = S.JOINT_NAMES.index("head")
    ends[head] = np.array([centers[head, 0], float(verts[:, 1].max()), centers[head, 2]])
    return dict(sorted(ends.items()))


def write_bvh(
    path: str | Path, char: Character, theta: Tensor, fps: float,  # θ [T, 54]
) -> Path:
    """Export our skeleton's motion θ [T, 54] at ``fps`` as a BVH file (metres, degrees)."""
    return save_bvh(character_bvh(char, theta, fps), path)
