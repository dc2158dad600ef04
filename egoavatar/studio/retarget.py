"""Retargeting: a BVH clip onto our 54-DoF skeleton (rest-pose alignment, per-joint global rotation transfer).

The source is first expressed in our axes (x = its left, y = up, z = where its toes point; mirrored and z-up
files included) and resampled (slerp of global rotations, linear root path). For each of our joints j
with a mapped source joint s(j), ΔR(t) = G_src(t)·G_src(rest)⁻¹ is the source joint's global rotation
relative to the source rest pose (the clip's calibration T-pose where it has one, else all channels zero),
and our target is G(t) = ΔR(t)·A_j·G_ref(j): G_ref is our global rotation in the calibration pose closest
to the source rest (the T-pose for CMU files, the rest A-pose for our own exports) and A_j the minimal
rotation taking our bone direction in that pose onto the source rest bone direction (limb joints; the
root aligns its hip-to-hip axis, the torso keeps its own shape), with the twist of the upper arms and
thighs calibrated so that our 1-DoF elbows and knees bend in the source's plane. Walking our joints
top-down, the local rotation G_achieved(parent)ᵀ·G(t) is expressed in the joint's rest bone frame,
decomposed onto its DoF axes (missing axes appended last and dropped; of the two Euler solutions the one
closer after clamping), clamped to the limits and composed again, so errors do not accumulate. The root
follows the source hip path scaled by the ratio of standing hip heights; by default the clip is then
shifted vertically so that our feet meet the floor (source skeletons end inside the foot, ours at the sole).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
import roma
import torch
from torch import Tensor

from egoavatar.bvh import Bvh, bvh_global, bvh_rest_positions, character_end_sites
from egoavatar.character import skeleton as S
from egoavatar.errors import InvalidInputError

if TYPE_CHECKING:
    from egoavatar.character.model import Character

JointMap = Mapping[str, "str | tuple[str, ...] | None"]  # our joint -> source joint (or candidates, or None)


def _sides(table: dict[str, tuple[str | None, str | None]]) -> dict[str, str | None]:
    """Expand {our joint without side: (left source, right source)} into both sides."""
    return {f"{side}_{k}": pair[i] for k, pair in table.items() for i, side in enumerate(("left", "right"))}


# Our forearm joint carries the pronation twist, which these sources keep on the joint after the
# forearm (CMU ASF ``lwrist``, MotionBuilder ``LeftHand``, Daz ``lHand``); our wrist takes the hand.
DEFAULT_JOINT_MAPS: dict[str, dict[str, str | tuple[str, ...] | None]] = {
    # cgspeed "MotionBuilder-friendly" CMU conversion (cmu_mb/)
    "cmu_mb": {
        "root": "Hips", "spine_lower": "LowerBack", "spine_middle": "Spine", "spine_upper": "Spine1",
        "neck": "Neck1", "head": "Head",
        **_sides({
            "clavicle": ("LeftShoulder", "RightShoulder"), "shoulder": ("LeftArm", "RightArm"),
            "elbow": ("LeftForeArm", "RightForeArm"), "forearm": ("LeftHand", "RightHand"),
            "wrist": ("LeftFingerBase", "RightFingerBase"),
            "hip": ("LeftUpLeg", "RightUpLeg"), "knee": ("LeftLeg", "RightLeg"), "ankle": ("LeftFoot", "RightFoot"),
            "toes": ("LeftToeBase", "RightToeBase"),
        }),
    },
    # CMU ASF joint names (cmu_other/16_01; the root is "root" in the ASF, "hip" in some conversions)
    "cmu_asf": {
        "root": ("root", "hip", "Hips"), "spine_lower": "lowerback", "spine_middle": "upperback",
        "spine_upper": "thorax", "neck": "upperneck", "head": "head",
        **_sides({
            "clavicle": ("lclavicle", "rclavicle"), "shoulder": ("lhumerus", "rhumerus"),
            "elbow": ("lradius", "rradius"), "forearm": ("lwrist", "rwrist"), "wrist": ("lhand", "rhand"),
            "hip": ("lfemur", "rfemur"), "knee": ("ltibia", "rtibia"), "ankle": ("lfoot", "rfoot"),
            "toes": ("ltoes", "rtoes"),
        }),
    },
    # cgspeed "Daz-friendly" conversion (cmu_other/10_04, 13_10, 14_07, 60_01_scaled): two spine joints, no toes
    "daz": {
        "root": "hip", "spine_lower": None, "spine_middle": "abdomen", "spine_upper": "chest",
        "neck": "neck", "head": "head",
        **_sides({
            "clavicle": ("lCollar", "rCollar"), "shoulder": ("lShldr", "rShldr"),
            "elbow": ("lForeArm", "rForeArm"), "forearm": ("lHand", "rHand"), "wrist": ("lHand", "rHand"),
            "hip": ("lThigh", "rThigh"), "knee": ("lShin", "rShin"), "ankle": ("lFoot", "rFoot"),
            "toes": (None, None),
        }),
    },
    # our own exports (write_bvh): the identity
    "egoavatar": {name: name for name in S.JOINT_NAMES},
}

# Which child continues the body chain where a joint has several (the root's, the upper spine's).
_MAIN_CHILD = {"root": "spine_lower", "spine_upper": "neck"}


# ----------------------------------------------------------------------------------------- joint maps
def _resolve(bvh: Bvh, wanted: str | tuple[str, ...]) -> str | None:
    """The first candidate name present in the file (exact, else case-insensitive), or None."""
    lower = {n.lower(): n for n in bvh.names}
    for cand in (wanted,) if isinstance(wanted, str) else wanted:
        if cand in bvh.names:
            return cand
        if cand.lower() in lower:
            return lower[cand.lower()]
    return None


def resolve_joint_map(
    bvh: Bvh, joint_map: JointMap | str | None = None,
) -> tuple[str, dict[str, int | None]]:
    """-> (scheme name, our joint -> source joint index or None); auto-detects among DEFAULT_JOINT_MAPS."""
    if isinstance(joint_map, str):
        if joint_map not in DEFAULT_JOINT_MAPS:
            raise InvalidInputError(f"unknown joint map {joint_map!r}; known: {', '.join(DEFAULT_JOINT_MAPS)}")
        scheme, table = joint_map, DEFAULT_JOINT_MAPS[joint_map]
    elif joint_map is None:

        def score(item: tuple[str, dict]) -> float:
            wanted = [v for v in item[1].values() if v is not None]
            return sum(_resolve(bvh, v) is not None for v in wanted) / len(wanted)

        scheme, table = max(DEFAULT_JOINT_MAPS.items(), key=score)
        if score((scheme, table)) < 0.5:
            raise InvalidInputError(
                f"{bvh.source}: cannot recognise the joint names ({', '.join(bvh.names[:12])}, ...); known "
                f"schemes: {', '.join(DEFAULT_JOINT_MAPS)}; pass joint_map={{our joint: source joint}} "
                f"(our joints: {', '.join(S.JOINT_NAMES)})")
    else:
        scheme, table = "custom", dict(joint_map)
        unknown = sorted(set(table) - set(S.JOINT_NAMES))
        if unknown:
            raise InvalidInputError(f"joint_map has keys that are not our joints: {', '.join(unknown)}; "
                                    f"our joints: {', '.join(S.JOINT_NAMES)}")
    resolved: dict[str, int | None] = {}
    missing = []
    for ours in S.JOINT_NAMES:
        wanted = table.get(ours)
        if wanted is None:
            resolved[ours] = None
            continue
        name = _resolve(bvh, wanted)
        if name is None:
            missing.append(f"{ours} <- {wanted if isinstance(wanted, str) else ' | '.join(wanted)}")
        resolved[ours] = None if name is None else bvh.names.index(name)
    if missing:
        raise InvalidInputError(
            f"{bvh.source}: joint map {scheme!r} names source joints the file lacks: {'; '.join(missing)}. "
            f"The file's joints: {', '.join(bvh.names)}")
    if resolved["root"] is None:
        raise InvalidInputError(f"{bvh.source}: joint map {scheme!r} must map our root")
    return scheme, resolved


# ----------------------------------------------------------------------------------------- calibration frames
def has_calibration_frame(bvh: Bvh) -> bool:
    """True when frame 0 is an added calibration pose, not captured motion."""
    # the cgspeed CMU conversions' T-pose: every rotation an integer number of degrees, unlike frame 1
    if bvh.num_frames < 2:
        return False
    rot_cols = [s + k for s, cs in zip(bvh.channel_starts(), bvh.channels, strict=True)
                for k, c in enumerate(cs) if c.endswith("rotation")]
    first = bvh.motion[0, rot_cols]
    return bool(np.all(np.abs(first - np.round(first)) < 1e-6) and np.any(first != 0)
                and not np.allclose(first, bvh.motion[1, rot_cols]))


# ----------------------------------------------------------------------------------------- geometry helpers
def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v


def source_frame(
    bvh: Bvh, mapping: dict[str, int | None], rest_frame: np.ndarray | None = None,  # [C] the source rest pose
) -> np.ndarray:
    """[3, 3] C taking source world axes to ours (x = the skeleton's left, y = up, z = where its toes point)."""
    # Read off the rest pose, snapped to a signed axis permutation when close to one. A mirrored source (its
    # "left" joints on its right) gives det C = −1; rotations convert as C·R·Cᵀ, which stays proper.
    rest, ends = bvh_rest_positions(bvh, rest_frame)

    def pos(ours: str) -> np.ndarray | None:
        s = mapping.get(ours)
        return None if s is None else rest[s]

    def first(*names: str) -> np.ndarray | None:
        return next((p for p in (pos(n) for n in names) if p is not None), None)

    root = rest[mapping["root"]]
    top = first("head", "neck", "spine_upper", "spine_middle")
    left = [(first(f"left_{n}"), first(f"right_{n}")) for n in ("hip", "shoulder", "clavicle", "knee")]
    left = [a - b for a, b in left if a is not None and b is not None and np.linalg.norm(a - b) > 1e-6]
    if top is None or not left or np.linalg.norm(top - root) < 1e-6:
        raise InvalidInputError(f"{bvh.source}: cannot tell up and left: map the head (or neck) and the left and "
                                "right hips (or shoulders)")
    up, lft = _unit(top - root), _unit(left[0])
    fwd = np.zeros(3)
    for side in ("left", "right"):
        s = mapping.get(f"{side}_ankle")
        if s is None:
            continue
        tip = pos(f"{side}_toes")
        if tip is None:
            tip = ends.get(s)
        if tip is None:
            kids = [j for j, p in enumerate(bvh.parents) if p == s]
            tip = rest[kids[0]] if kids else None
        if tip is not None:
            fwd += tip - rest[s]
    fwd -= up * (fwd @ up)
    if np.linalg.norm(fwd) < 1e-6:
        fwd = np.cross(lft, up)  # no feet: trust the handedness
    fwd = _unit(fwd)
    axes = [int(np.argmax(np.abs(v))) for v in (lft, up, fwd)]
    if all(np.abs(v).max() > 0.8 for v in (lft, up, fwd)) and len(set(axes)) == 3:
        rows = []
        for v, a in zip((lft, up, fwd), axes, strict=True):
            e = np.zeros(3)
            e[a] = np.sign(v[a])
            rows.append(e)
        return np.stack(rows)
    lft = _unit(lft - up * (lft @ up))
    f = np.cross(lft, up)
    return np.stack([lft, up, f if f @ fwd >= 0 else -f])


def _min_rotation(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """[3, 3] the smallest rotation taking direction u onto direction v."""
    u, v = _unit(u), _unit(v)
    axis = np.cross(u, v)
    s, c = float(np.linalg.norm(axis)), float(u @ v)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        axis, s = np.cross(u, np.eye(3)[int(np.argmin(np.abs(u)))]), 0.0  # opposite: half a turn about any normal
    return _rotation_about(axis, math.atan2(s, c))


def _children(parents: list[int]) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {j: [] for j in range(len(parents))}
    for j, p in enumerate(parents):
        if p >= 0:
            out[p].append(j)
    return out


def _subtree(parents: list[int], j: int) -> list[int]:
    kids = _children(parents)
    out, todo = [], [j]
    while todo:
        k = todo.pop()
        out.append(k)
        todo.extend(kids[k])
    return out


def _main_chain(j: int, parents: list[int]) -> list[int]:
    """Our joints below j along the body chain (the first/main child each time)."""
    kids = _children(parents)
    out: list[int] = []
    while kids[j]:
        main = _MAIN_CHILD.get(S.JOINT_NAMES[j])
        j = S.JOINT_NAMES.index(main) if main is not None else kids[j][0]
        out.append(j)
    return out


def _bone_pairs(
    mapping: dict[str, int | None], ours: np.ndarray, src: np.ndarray, parents: list[int],  # [24, 3], [Js, 3]
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Our joint -> (our bone direction, source bone direction) in the two rest poses."""
    # the root: its hip-to-hip axis; others: towards the first joint down the chain that maps to another source
    # joint at a distance (CMU's zero-length LowerBack, Neck, FingerBase are skipped this way)
    idx = [mapping[n] for n in S.JOINT_NAMES]
    pairs = {}
    lh, rh = S.JOINT_NAMES.index("left_hip"), S.JOINT_NAMES.index("right_hip")
    if idx[lh] is not None and idx[rh] is not None and np.linalg.norm(src[idx[lh]] - src[idx[rh]]) > 1e-6:
        pairs[0] = (ours[lh] - ours[rh], src[idx[lh]] - src[idx[rh]])  # the pelvis: its hip-to-hip axis
    for j, s in enumerate(idx):
        if s is None or j == 0:
            continue
        for k in _main_chain(j, parents):
            sk = idx[k]
            if sk is None or sk == s:
                continue
            d_src, d_ours = src[sk] - src[s], ours[k] - ours[j]
            if np.linalg.norm(d_src) > 1e-6 and np.linalg.norm(d_ours) > 1e-6:
                pairs[j] = (d_ours, d_src)
                break
    return pairs


LIMB_JOINTS = frozenset(S.JOINT_NAMES.index(f"{s}_{j}") for s in ("left", "right") for j in (
    "shoulder", "elbow", "forearm", "wrist", "hip", "knee", "ankle", "toes"))


def _alignments(
    pairs: dict[int, tuple[np.ndarray, np.ndarray]], parents: list[int], align: str,
) -> np.ndarray:  # [24, 3, 3]
    """A_j [24, 3, 3]: minimal rotations of our bone directions onto the source's; other joints keep their parent's."""
    # align "limbs": the root (hip axis) and the arm and leg joints, so the torso and clavicles keep their own
    # shape; "all"; "none".
    A = np.tile(np.eye(3), (S.NUM_JOINTS, 1, 1))
    chosen = {"limbs": LIMB_JOINTS | {0}, "all": frozenset(range(S.NUM_JOINTS)), "none": frozenset()}[align]
    for j in range(S.NUM_JOINTS):
        if j in pairs and j in chosen:
            A[j] = _min_rotation(*pairs[j])
        elif parents[j] >= 0:
            A[j] = A[parents[j]]
    return A


_HINGES = tuple((f"{s}_{u}", f"{s}_{h}") for s in ("left", "right") for u, h in (("shoulder", "elbow"), ("hip", "knee")))


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """[3, 3] rotation by ``angle`` about ``axis``."""
    return roma.rotvec_to_rotmat(torch.as_tensor(_unit(axis) * angle)).numpy()


def _angle_about(axis: np.ndarray, a: np.ndarray, b: np.ndarray) -> float | None:
    """Signed angle about the unit ``axis`` from a to b, both projected onto the plane normal to it."""
    p, q = a - axis * (a @ axis), b - axis * (b @ axis)
    if np.linalg.norm(p) < 1e-6 or np.linalg.norm(q) < 1e-6:
        return None
    return math.atan2(float(axis @ np.cross(p, q)), float(p @ q))


def _calibrate_hinges(
    A: np.ndarray,  # [24, 3, 3]
    delta: Tensor,  # [T, Js, 3, 3] source ΔR in our axes
    col: dict[int, int],  # source joint -> its column in delta
    mapping: dict[str, int | None],
    G_ref: np.ndarray,  # [24, 3, 3] our global rotations in the reference pose
    frames: np.ndarray,  # [24, 3, 3] our rest bone frames
    parents: list[int],
    pairs: dict[int, tuple[np.ndarray, np.ndarray]],
    min_flexion: float = math.radians(15.0),
) -> np.ndarray:  # [24, 3, 3]
    """Fix the twist that bone directions leave open so our 1-DoF elbows and knees bend in the source's plane."""
    # The source's flexion axis is measured from the clip (mean axis of ΔR_upperᵀ·ΔR_hinge where it bends);
    # the upper limb's A is twisted about its bone so that our hinge x-axis lands on it, the limb below follows,
    # and the hinge's own A is the upper limb's turned about the flexion axis to match the lower bone.
    A = A.copy()
    for upper, hinge in _HINGES:
        u, h = S.JOINT_NAMES.index(upper), S.JOINT_NAMES.index(hinge)
        su, sh = mapping.get(upper), mapping.get(hinge)
        if su is None or sh is None or su == sh or u not in pairs:
            continue
        rel = roma.rotmat_to_rotvec(delta[:, col[su]].transpose(-1, -2) @ delta[:, col[sh]])  # [T, 3]
        ang = rel.norm(dim=-1)
        bent = ang > min_flexion
        if int(bent.sum()) < 3:
            continue
        axis = _unit((rel[bent] / ang[bent, None]).mean(dim=0).numpy())
        bone = _unit(pairs[u][1])
        psi = _angle_about(bone, A[u] @ G_ref[u] @ frames[h][:, 0], axis)
        if psi is None:
            continue
        twist = _rotation_about(bone, psi)
        for k in [u] + [k for k in range(u + 1, S.NUM_JOINTS) if _is_below(k, u, parents)]:
            A[k] = twist @ A[k]
        phi = _angle_about(axis, A[u] @ pairs[h][0], pairs[h][1]) if h in pairs else None
        A[h] = _rotation_about(axis, phi or 0.0) @ A[u]
    return A


def _is_below(k: int, u: int, parents: list[int]) -> bool:
    while k >= 0:
        k = parents[k]
        if k == u:
            return True
    return False


def _hip_height(
    root: np.ndarray, legs: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]],  # (hip, knee, ankle, sole y)
) -> float:
    """Standing hip height of a skeleton with straightened legs: pelvis drop + thigh + shin + ankle above the sole."""
    h = [(root[1] - hip[1]) + np.linalg.norm(knee - hip) + np.linalg.norm(ankle - knee) + max(ankle[1] - sole, 0.0)
         for hip, knee, ankle, sole in legs]
    return float(np.mean(h))


def standing_hip_height(char: Character) -> float:
    """Our skeleton's standing hip height as ``_hip_height`` measures it (the floor is the template's lowest point)."""
    c = char.joint_centers.double().numpy()
    floor = float(char.template.vertices[:, 1].min())
    J = S.JOINT_NAMES.index
    legs = [(c[J(f"{s}_hip")], c[J(f"{s}_knee")], c[J(f"{s}_ankle")], floor) for s in ("left", "right")]
    return _hip_height(c[0], legs)


def _source_hip_height(
    bvh: Bvh, mapping: dict[str, int | None], C: np.ndarray, rest_frame: np.ndarray | None,  # [3, 3], [C]
) -> float:
    rest, ends = bvh_rest_positions(bvh, rest_frame)
    rest = rest @ C.T
    ends = {j: e @ C.T for j, e in ends.items()}
    legs = []
    for side in ("left", "right"):
        ids = [mapping.get(f"{side}_{n}") for n in ("hip", "knee", "ankle")]
        if any(i is None for i in ids):
            continue
        foot = _subtree(bvh.parents, ids[2])
        sole = min([rest[j, 1] for j in foot] + [ends[j][1] for j in foot if j in ends])
        legs.append((rest[ids[0]], rest[ids[1]], rest[ids[2]], sole))
    root = rest[mapping["root"]]
    if not legs:  # no legs mapped: the root's height above the lowest rest point
        lowest = min([float(rest[:, 1].min())] + [float(e[1]) for e in ends.values()])
        return float(root[1] - lowest)
    return _hip_height(root, legs)


def _ground_height(
    char: Character, theta: Tensor, quantile: float = 0.05,  # θ [T, 54]
) -> float:
    """How far above the floor our feet are over a clip: a low quantile over frames of the lowest joint or tip."""
    T = char.forward_kinematics(theta)
    c = char.joint_centers.to(theta)
    heights = [((T[..., :3, :3] @ c[..., None])[..., 0] + T[..., :3, 3])[..., 1]]
    for j, tip in character_end_sites(char).items():
        heights.append((T[:, j, 1, :3] @ torch.as_tensor(tip).to(theta) + T[:, j, 1, 3])[:, None])
    lowest = torch.cat(heights, dim=1).min(dim=1).values
    return float(torch.quantile(lowest, quantile)) - float(char.template.vertices[:, 1].min())


# ----------------------------------------------------------------------------------------- rotations
def _slerp(R0: Tensor, R1: Tensor, w: Tensor) -> Tensor:
    """Geodesic interpolation R0·exp(w·log(R0ᵀR1)): [..., 3, 3], [..., 3, 3], [...] -> [..., 3, 3]."""
    delta = roma.rotmat_to_rotvec(R0.transpose(-1, -2) @ R1)
    return R0 @ roma.rotvec_to_rotmat(delta * w[..., None])


def resample(
    rotations: Tensor, positions: Tensor, frame_time: float, fps: float,  # [T, J, 3, 3], [T, P, 3]
) -> tuple[Tensor, Tensor]:  # [T', J, 3, 3], [T', P, 3]
    """Resample to ``fps`` over the same span (slerp of rotations, linear positions); T' = ⌊(T−1)·dt·fps⌋ + 1."""
    T = rotations.shape[0]
    if T == 0:
        raise InvalidInputError("cannot resample a clip with no frames")
    span = (T - 1) * frame_time
    n = math.floor(span * fps + 1e-6) + 1
    u = torch.arange(n, dtype=torch.float64) / fps / frame_time  # fractional source frame of each sample
    i0 = u.floor().long().clamp(max=T - 1)
    i1 = (i0 + 1).clamp(max=T - 1)
    w = (u - i0).clamp(0.0, 1.0)
    R = _slerp(rotations[i0], rotations[i1], w[:, None].expand(-1, rotations.shape[1]))
    P = positions[i0] + (positions[i1] - positions[i0]) * w[:, None, None]
    return R, P


def _fit_dofs(
    L: Tensor, axes: list[int], lo: Tensor, hi: Tensor,  # [T, 3, 3] bone-frame rotation, k axes, [k], [k]
) -> Tensor:  # [T, k] angles (radians) within the limits
    """Angles about ``axes`` (applied in order) closest to L after clamping."""
    # the Euler decomposition with the missing axes appended last and dropped; of its two solutions, the one
    # whose clamped rotation is closer to L
    k = len(axes)
    order = list(axes) + [a for a in range(3) if a not in axes]
    conv = "".join("XYZ"[a] for a in order)
    e1 = roma.rotmat_to_euler(conv, L)
    e2 = torch.stack([e1[:, 0] + math.pi, math.pi - e1[:, 1], e1[:, 2] + math.pi], dim=1)
    e2 = torch.remainder(e2 + math.pi, 2 * math.pi) - math.pi
    best, best_err = None, None
    for e in (e1, e2):
        a = torch.maximum(torch.minimum(e[:, :k], hi), lo)
        full = torch.zeros_like(e)
        full[:, :k] = a
        R = roma.euler_to_rotmat(conv, full)
        err = roma.rotmat_geodesic_distance(R, L)
        if best is None:
            best, best_err = a, err
        else:
            take = err < best_err - 1e-9
            best = torch.where(take[:, None], a, best)
            best_err = torch.where(take, err, best_err)
    return best


# ----------------------------------------------------------------------------------------- retargeting
def retarget(
    bvh: Bvh,
    char: Character,
    joint_map: JointMap | str | None = None,  # our joint -> source joint, or a DEFAULT_JOINT_MAPS name; None: detect
    fps: float = 25.0,
    drop_first_frame: bool | None = None,  # drop an added calibration frame; None: when has_calibration_frame says so
    source_rest: str = "auto",  # "zero" (all channels), "calibration" (bvh.rest_frame or the dropped frame), "auto"
    reference: str | None = None,  # our pose matching the source rest ("rest" or "tpose"); None: the closer one
    origin: tuple[float, float] | None = (0.0, 0.0),  # where (x, z) the root starts; None: the scaled source path
    source_floor: float | None = None,  # source up-axis height where its lowest point stands; None: ground our feet
    hinge_twist: bool = True,  # calibrate upper-arm/thigh twist so our 1-DoF elbows and knees bend in plane
    align: str = "limbs",  # which joints get the bone-direction correction A_j: "limbs", "all", "none"
) -> Tensor:  # θ [T', 54] float32
    """A BVH clip -> θ of our skeleton at ``fps`` (T' = ⌊(T−1)·dt·fps⌋ + 1 frames), within the DoF limits."""
    if not (math.isfinite(fps) and fps > 0):
        raise InvalidInputError(f"fps must be positive, got {fps}")
    if align not in ("limbs", "all", "none"):
        raise InvalidInputError(f"align must be 'limbs', 'all' or 'none', got {align!r}")
    if source_rest not in ("auto", "zero", "calibration"):
        raise InvalidInputError(f"source_rest must be 'auto', 'zero' or 'calibration', got {source_rest!r}")
    scheme, mapping = resolve_joint_map(bvh, joint_map)
    if drop_first_frame is None:
        drop_first_frame = bvh.rest_frame is None and has_calibration_frame(bvh)
    motion = bvh.motion[1:] if drop_first_frame else bvh.motion
    if motion.shape[0] == 0:
        raise InvalidInputError(f"{bvh.source}: the clip has no frames to retarget")
    calibration = bvh.rest_frame if bvh.rest_frame is not None else (bvh.motion[0] if drop_first_frame else None)
    if source_rest == "calibration" and calibration is None:
        raise InvalidInputError(f"{bvh.source}: source_rest='calibration' but the clip has no calibration frame")
    rest_row = None if source_rest == "zero" or calibration is None else calibration

    # --- the source in our axes, relative to its rest pose, resampled
    C = source_frame(bvh, mapping, rest_row)
    Ct = torch.as_tensor(C)
    src_ids = sorted({s for s in mapping.values() if s is not None})
    col = {s: i for i, s in enumerate(src_ids)}
    G_src, P_src = bvh_global(bvh, motion)
    R_rest = bvh_global(bvh, np.zeros((1, bvh.num_channels)) if rest_row is None else rest_row[None])[0][0]
    R_src = Ct @ (G_src[:, src_ids] @ R_rest[src_ids].transpose(-1, -2)) @ Ct.T  # ΔR(t) in our axes
    P_root = P_src[:, mapping["root"]] @ Ct.T
    del G_src, P_src
    R_src, P_root = resample(R_src, P_root[:, None], bvh.frame_time, fps)
    P_root = P_root[:, 0]
    T = R_src.shape[0]

    # --- rest alignment: our reference pose and the per-joint corrections A_j
    rest_src = bvh_rest_positions(bvh, rest_row)[0] @ C.T
    parents = char.joint_parents.tolist()
    refs = ["rest", *(p for p in ("tpose",) if p in char.poses)] if reference is None else [reference]
    best = None
    for name in refs:
        Tref = char.forward_kinematics(char.named_pose(name).double()[None])[0]
        pos_ref = (Tref[:, :3, :3] @ char.joint_centers.double()[..., None])[..., 0] + Tref[:, :3, 3]
        pairs = _bone_pairs(mapping, pos_ref.numpy(), rest_src, parents)
        cost = np.mean([math.acos(np.clip(_unit(a) @ _unit(b), -1, 1)) for a, b in pairs.values()]) if pairs else 0.0
        if best is None or cost < best[0]:
            best = (cost, name, Tref[:, :3, :3], pairs)
    _, ref_name, G_ref, pairs = best
    A = _alignments(pairs, parents, align)
    if hinge_twist:
        A = _calibrate_hinges(A, R_src, col, mapping, G_ref.numpy(), char.joint_frames.double().numpy(), parents,
                              pairs)
    A_t = torch.as_tensor(A)

    # --- top-down transfer
    slots, axes = S.joint_dof_slots(), S.joint_dof_axes()
    frames = char.joint_frames.double()
    lo, hi = char.theta_min.double(), char.theta_max.double()
    theta = torch.zeros(T, S.NUM_DOF, dtype=torch.float64)
    G_ach: list[Tensor] = []
    for j, name in enumerate(S.JOINT_NAMES):
        s = mapping[name]
        target = None if s is None else R_src[:, col[s]] @ A_t[j] @ G_ref[j]
        if parents[j] < 0:
            rv = roma.rotmat_to_rotvec(target)
            theta[:, 3:6] = rv
            G_ach.append(roma.rotvec_to_rotmat(rv))
            continue
        G_parent = G_ach[parents[j]]
        if target is None:
            G_ach.append(G_parent)
            continue
        F = frames[j]
        L = F.T @ (G_parent.transpose(-1, -2) @ target) @ F
        k = int((slots[j] >= 0).sum())
        idx = torch.as_tensor(slots[j, :k])
        conv = "".join("XYZ"[a] for a in axes[j, :k].tolist())
        ang = _fit_dofs(L, axes[j, :k].tolist(), lo[idx], hi[idx])
        theta[:, idx] = ang
        G_ach.append(G_parent @ (F @ roma.euler_to_rotmat(conv, ang).reshape(T, 3, 3) @ F.T))

    # --- root translation: the source hip path scaled by the ratio of standing hip heights
    scale = standing_hip_height(char) / _source_hip_height(bvh, mapping, C, rest_row)
    c_root = char.joint_centers[0].double()
    path = P_root * scale
    theta[:, 1] = (P_root[:, 1] - (source_floor or 0.0)) * scale - c_root[1]
    if origin is None:
        theta[:, 0] = path[:, 0] - c_root[0]
        theta[:, 2] = path[:, 2] - c_root[2]
    else:
        theta[:, 0] = path[:, 0] - path[0, 0] + origin[0] - c_root[0]
        theta[:, 2] = path[:, 2] - path[0, 2] + origin[1] - c_root[2]
    if source_floor is None:
        theta[:, 1] -= _ground_height(char, theta)
    out = char.clamp(theta).float()
    if not torch.isfinite(out).all():
        raise InvalidInputError(f"{bvh.source}: retargeting produced non-finite values (scheme {scheme}, "
                                f"reference {ref_name})")
    return out
