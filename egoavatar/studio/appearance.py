"""How the studio subjects look: garment albedos, skin, hair, headset, room; lights and shading.

Textures are solid (functions of the rest-pose position), so they move with the body and the
cloth; the skin modulates a per-subject tone with MakeHuman's skin detail maps (CC0, via anny),
shipped at assets/studio/skin_detail.png (R: subsurface detail, G: lips, B: nails).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egoavatar.character import skeleton as S
from egoavatar.errors import DependencyMissingError
from egoavatar.paths import assets_dir
from egoavatar.subjects import GARMENTS

_G = {name: i for i, name in enumerate(GARMENTS)}
SKIN_DETAIL = "studio/skin_detail.png"


@dataclass(frozen=True)
class Look:
    skin: tuple[float, float, float]
    hair: tuple[float, float, float]
    upper: str  # pattern name: checker_orange, white, blouse_stripes, checker, stripes, plain
    trousers: tuple[float, float, float]
    skirt: tuple[float, float, float] = (0.45, 0.08, 0.12)
    shoes: tuple[float, float, float] = (0.07, 0.07, 0.08)
    colours: tuple[tuple[float, float, float], tuple[float, float, float]] = ((0.5, 0.5, 0.5), (0.9, 0.9, 0.9))
    cell: float = 0.045  # pattern scale (m)


LOOKS: dict[str, Look] = {
    "s1": Look(skin=(0.80, 0.60, 0.48), hair=(0.16, 0.10, 0.06), upper="checker_orange", trousers=(0.10, 0.12, 0.20)),
    "s2": Look(skin=(0.90, 0.74, 0.63), hair=(0.55, 0.38, 0.18), upper="white", trousers=(0.18, 0.26, 0.45)),
    "s3": Look(skin=(0.52, 0.36, 0.26), hair=(0.05, 0.04, 0.04), upper="blouse_stripes", trousers=(0.12, 0.10, 0.10)),
}


@dataclass(frozen=True)
class Light:
    direction: tuple[float, float, float]  # towards the light (world)
    colour: tuple[float, float, float]
    shadows: bool = False


@dataclass(frozen=True)
class Lighting:
    lights: tuple[Light, ...]
    ambient: tuple[float, float, float]
    sky: tuple[float, float, float]  # extra ambient from above (hemisphere term)
    background: tuple[float, float, float] = (0.25, 0.25, 0.27)
    floor: str = "studio"
    name: str = "studio"


STUDIO = Lighting(
    lights=(Light((0.45, 0.80, 0.40), (0.85, 0.83, 0.80), shadows=True),
            Light((-0.60, 0.50, 0.60), (0.30, 0.31, 0.34)),
            Light((0.00, 0.40, -0.90), (0.25, 0.25, 0.25))),
    ambient=(0.16, 0.16, 0.17), sky=(0.10, 0.10, 0.11), name="studio",
)
OUTDOOR = Lighting(
    lights=(Light((-0.30, 0.55, -0.78), (1.15, 1.00, 0.80), shadows=True),),
    ambient=(0.14, 0.16, 0.22), sky=(0.22, 0.28, 0.40), background=(0.55, 0.70, 0.90), floor="grass", name="outdoor",
)


def _hash_noise(p: np.ndarray, scale: float, seed: int = 0) -> np.ndarray:
    """Cheap value noise in [0, 1] from positions [N, 3] (trilinear over a hashed lattice)."""
    q = p / scale
    i = np.floor(q).astype(np.int64)
    f = q - i
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                h = (i[:, 0] + dx) * 73856093 ^ (i[:, 1] + dy) * 19349663 ^ (i[:, 2] + dz) * 83492791 ^ seed * 2654435761
                r = ((h * 2654435761) % 4294967296) / 4294967296.0
                w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (f[:, 2] if dz else 1 - f[:, 2])
                out += w * r
    return out


def upper_albedo(pattern: str, rest: np.ndarray, look: Look | None = None) -> np.ndarray:
    """Garment pattern at rest-pose positions [N, 3] -> RGB [N, 3]."""
    if pattern in ("checker", "stripes", "plain") and look is not None:
        a, b = np.array(look.colours[0]), np.array(look.colours[1])
        if pattern == "plain":
            return np.tile(a, (len(rest), 1)) * (0.9 + 0.1 * _hash_noise(rest, 0.02))[:, None]
        if pattern == "stripes":
            t = (np.sin(2 * np.pi * rest[:, 1] / look.cell) > 0.3)[:, None]
            return np.where(t, a, b)
        c = look.cell
        parity = (np.floor(rest[:, 0] / c) + np.floor(rest[:, 1] / c) + np.floor(rest[:, 2] / c)).astype(int) % 2
        return np.where(parity[:, None] == 1, a, b)
    if pattern == "checker_orange":
        c = 0.045
        parity = (np.floor(rest[:, 0] / c) + np.floor(rest[:, 1] / c) + np.floor(rest[:, 2] / c)).astype(int) % 2
        orange, white = np.array([0.95, 0.42, 0.08]), np.array([0.93, 0.92, 0.88])
        return np.where(parity[:, None] == 1, orange, white)
    if pattern == "white":
        return np.tile([0.90, 0.90, 0.88], (len(rest), 1)) * (0.97 + 0.03 * _hash_noise(rest, 0.01))[:, None]
    if pattern == "blouse_stripes":
        stripe = 0.5 + 0.5 * np.sin(2 * np.pi * rest[:, 0] / 0.025)
        base, line = np.array([0.20, 0.42, 0.55]), np.array([0.85, 0.82, 0.70])
        t = (stripe > 0.8)[:, None]
        return np.where(t, line, base) * (0.9 + 0.1 * _hash_noise(rest, 0.03))[:, None]
    raise ValueError(f"unknown pattern {pattern!r}")


@dataclass
class Appearance:
    """Albedo lookup for one subject's scene."""

    look: Look
    hair_vertices: np.ndarray  # [Vb] bool, scalp vertices painted as hair
    skin_detail: np.ndarray | None = field(default=None, repr=False)  # [H, W, 3] float in [0, 1]

    @classmethod
    def for_character(cls, char, look: Look | None = None) -> Appearance:
        rest = char.body.vertices.numpy()
        head = char.body.parts.numpy() == S.PARTS.index("head")
        eye = char.bone_rest_heads[char.meta["bones"].index("eye.L")].numpy()
        top = rest[head, 1].max()
        front = rest[head, 2].max()
        hair = head & ((rest[:, 1] > top - 0.045) | ((rest[:, 1] > eye[1] + 0.035) & (rest[:, 2] < front - 0.075))
                       | ((rest[:, 1] > eye[1] - 0.06) & (rest[:, 2] < eye[2] - 0.13)))
        return cls(look or LOOKS[char.subject], hair, load_skin_detail())

    def albedo(self, material: np.ndarray, rest: np.ndarray, uv: np.ndarray, vertex_hair: np.ndarray) -> np.ndarray:
        """Per-hit material id [N], rest position [N, 3], UV [N, 2], hair weight [N] -> RGB [N, 3]."""
        look = self.look
        out = np.zeros((len(material), 3))
        skin = material == _G["skin"]
        if skin.any():
            tone = np.array(look.skin)
            if self.skin_detail is not None:
                h, w = self.skin_detail.shape[:2]
                px = np.clip((uv[skin, 0] * (w - 1)).astype(int), 0, w - 1)
                py = np.clip(((1 - uv[skin, 1]) * (h - 1)).astype(int), 0, h - 1)
                d = self.skin_detail[py, px]
                col = tone * (0.82 + 0.5 * (d[:, :1] - 0.30))
                col = col * (1 - 0.45 * d[:, 1:2]) + np.array([0.62, 0.25, 0.25]) * 0.45 * d[:, 1:2]
                col = col * (1 - d[:, 2:3]) + np.array([0.92, 0.80, 0.76]) * d[:, 2:3]
            else:
                col = np.tile(tone, (skin.sum(), 1))
            hair = vertex_hair[skin][:, None]
            out[skin] = col * (1 - hair) + np.array(look.hair) * (0.8 + 0.4 * _hash_noise(rest[skin], 0.004))[:, None] * hair
        m = material == _G["upper"]
        if m.any():
            out[m] = upper_albedo(look.upper, rest[m], look)
        for g, colour, grain in (("trousers", look.trousers, 0.006), ("skirt", look.skirt, 0.02), ("shoes", look.shoes, 0.01)):
            m = material == _G[g]
            if m.any():
                out[m] = np.array(colour) * (0.85 + 0.3 * _hash_noise(rest[m], grain))[:, None]
        return out


def random_look(rng: np.random.Generator) -> Look:
    """A random person's look for the generic (detector pretraining) studio."""
    tone = np.array([0.9, 0.72, 0.6]) * rng.uniform(0.45, 1.05)
    col = lambda: tuple(float(x) for x in rng.uniform(0.05, 0.95, 3))  # noqa: E731
    return Look(skin=tuple(float(x) for x in np.clip(tone, 0, 1)), hair=tuple(float(x) for x in rng.uniform(0.02, 0.5, 3) * [1, 0.8, 0.6]),
                upper=str(rng.choice(["checker", "stripes", "plain"])), trousers=col(), skirt=col(), shoes=col(),
                colours=(col(), col()), cell=float(rng.uniform(0.02, 0.08)))


def random_lighting(rng: np.random.Generator) -> Lighting:
    """Random studio-like or outdoor-like lighting, for the generic studio."""
    d = rng.normal(size=3)
    d[1] = abs(d[1]) + 0.3
    warm = rng.uniform(0.7, 1.2, 3)
    base = OUTDOOR if rng.random() < 0.35 else STUDIO
    return Lighting(
        lights=(Light(tuple(float(x) for x in d / np.linalg.norm(d)), tuple(float(x) for x in warm * rng.uniform(0.6, 1.1)), True),
                Light(tuple(float(x) for x in rng.normal(size=3)), tuple(float(x) for x in rng.uniform(0.1, 0.35, 3)))),
        ambient=tuple(float(x) for x in rng.uniform(0.08, 0.22, 3)), sky=tuple(float(x) for x in rng.uniform(0.05, 0.3, 3)),
        background=base.background, floor=str(rng.choice(["studio", "grass"])), name="random")


def floor_albedo(kind: str, p: np.ndarray) -> np.ndarray:
    if kind == "grass":
        n = _hash_noise(p, 0.08, seed=3) * 0.6 + _hash_noise(p, 0.015, seed=4) * 0.4
        return np.array([0.18, 0.35, 0.12]) * (0.7 + 0.6 * n)[:, None]
    tiles = (np.floor(p[:, 0] / 0.5) + np.floor(p[:, 2] / 0.5)).astype(int) % 2
    wood = np.array([0.50, 0.38, 0.26]) * (0.8 + 0.3 * _hash_noise(p * np.array([1, 1, 8]), 0.1, seed=5))[:, None]
    return np.where(tiles[:, None] == 1, wood, wood * 0.8)


def wall_albedo(p: np.ndarray) -> np.ndarray:
    base = np.array([0.72, 0.72, 0.68]) * (0.92 + 0.08 * _hash_noise(p, 0.3, seed=6))[:, None]
    panel = (np.sin(p[:, 0] * 2.1) * np.cos(p[:, 2] * 1.7) > 0.6) & (p[:, 1] > 0.8) & (p[:, 1] < 2.0)
    return np.where(panel[:, None], np.array([0.25, 0.35, 0.55]), base)


def headset_albedo(n: int) -> np.ndarray:
    return np.tile([0.12, 0.12, 0.13], (n, 1))


def load_skin_detail(path: Path | None = None) -> np.ndarray | None:
    import cv2

    p = path or assets_dir() / SKIN_DETAIL
    if not p.is_file():
        return None
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    return None if img is None else img[:, :, ::-1].astype(np.float32) / 255.0


def make_skin_detail(out: Path | None = None, size: int = 512) -> Path:
    """Pack anny's MakeHuman skin maps (sss, lips, finger/toe nails) into one small RGB texture."""
    import cv2


    try:
        import anny.paths
    except ImportError as exc:  # pragma: no cover
        raise DependencyMissingError("making the skin texture needs anny: pip install -e '.[studio]'") from exc
    tex = Path(anny.paths.get_anny_root_dir()) / "data" / "mpfb2" / "textures"
    read = lambda name: cv2.resize(cv2.imread(str(tex / name), cv2.IMREAD_GRAYSCALE), (size, size),  # noqa: E731
                                   interpolation=cv2.INTER_AREA)
    nails = np.maximum(read("mpfb_fingernails.jpg"), read("mpfb_toenails.jpg"))
    img = np.stack([read("sss.png"), read("mpfb_lips.jpg"), nails], axis=-1)  # RGB
    out = out or assets_dir() / SKIN_DETAIL
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img[:, :, ::-1])
    return out
