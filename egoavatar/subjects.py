"""The three studio subjects (paper §6.1): fixed anny phenotypes and their clothing layout.

Phenotype values are anny's normalised parameters in [0, 1] (gender 0 = female, 1 = male; age's
anchors are newborn, baby, child, young, old at -1/3, 0, 1/3, 2/3, 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from egoavatar.errors import NotFoundError

# Garment ids stored per vertex; 0 is exposed skin.
GARMENTS: tuple[str, ...] = ("skin", "upper", "trousers", "shoes", "skirt")


@dataclass(frozen=True)
class Subject:
    name: str
    description: str
    phenotype: dict[str, float]
    # joint (skeleton.JOINTS name) -> garment id covering the vertices that joint dominates
    clothing: dict[str, int] = field(default_factory=dict)


def _layout(upper: tuple[str, ...], lower: dict[str, int]) -> dict[str, int]:
    layout = {j: 1 for j in ("root", "spine_lower", "spine_middle", "spine_upper")}
    for side in ("left", "right"):
        for j in upper:
            layout[f"{side}_{j}"] = 1
        for j, g in lower.items():
            layout[f"{side}_{j}"] = g
        layout[f"{side}_ankle"] = layout[f"{side}_toes"] = 3
    return layout


SUBJECTS: dict[str, Subject] = {
    "s1": Subject(
        "s1",
        "orange-white checkerboard pullover (long sleeves), dark trousers, shoes",
        {"gender": 1.0, "age": 0.78, "muscle": 0.55, "weight": 0.5, "height": 0.5, "proportions": 0.5},
        _layout(("clavicle", "shoulder", "elbow", "forearm"), {"hip": 2, "knee": 2}),
    ),
    "s2": Subject(
        "s2",
        "plain white T-shirt (short sleeves), jeans, shoes",
        {"gender": 0.0, "age": 0.72, "muscle": 0.45, "weight": 0.45, "height": 0.28, "proportions": 0.6},
        _layout(("clavicle", "shoulder"), {"hip": 2, "knee": 2}),
    ),
    "s3": Subject(
        "s3",
        "loose long-sleeve blouse with rich wrinkles, knee-length skirt over leggings, shoes",
        {"gender": 0.3, "age": 0.85, "muscle": 0.4, "weight": 0.65, "height": 0.36, "proportions": 0.4},
        _layout(("clavicle", "shoulder", "elbow", "forearm"), {"hip": 4, "knee": 2}),
    ),
}


def random_subject(rng, name: str) -> tuple[Subject, str]:
    """A random phenotype wearing one of the three subjects' clothing layouts -> (subject, style of)."""
    style = str(rng.choice(list(SUBJECTS)))
    pheno = {"gender": float(rng.uniform(0, 1)), "age": float(rng.uniform(0.6, 0.95)), "muscle": float(rng.uniform(0.2, 0.8)),
             "weight": float(rng.uniform(0.2, 0.8)), "height": float(rng.uniform(0.15, 0.7)),
             "proportions": float(rng.uniform(0.2, 0.8))}
    return Subject(name, f"random phenotype dressed like {style}", pheno, SUBJECTS[style].clothing), style


def get_subject(name: str) -> Subject:
    try:
        return SUBJECTS[name.lower()]
    except KeyError:
        raise NotFoundError(f"unknown subject {name!r}; known: {', '.join(SUBJECTS)}") from None
