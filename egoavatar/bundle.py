"""Avatar bundles: a directory with manifest.json and the files of one subject's avatar.

manifest.json = {"schema_version", "subject", "created_by", "components": {name: {"file",
"sha256", "bytes", "command"}}}. Loading verifies every hash before anything is used.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from egoavatar.character.model import Character
from egoavatar.errors import BundleError, NotFoundError
from egoavatar.paths import avatars_dir

MANIFEST = "manifest.json"
SCHEMA_VERSION = 1


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def resolve_bundle_dir(avatar: str | Path) -> Path:
    """An avatar name ("s1") or a bundle directory -> the bundle directory."""
    p = Path(avatar)
    if p.is_dir():
        return p
    candidate = avatars_dir() / str(avatar)
    if candidate.is_dir():
        return candidate
    known = sorted(d.name for d in avatars_dir().glob("*") if (d / MANIFEST).is_file())
    raise NotFoundError(f"unknown avatar {str(avatar)!r}; known: {', '.join(known) or 'none'}")


# a component's history that outlives re-registering it (the runs of its chain that were not adopted)
KEPT_ON_REREGISTER = ("rejected_runs",)


def register_component(bundle_dir: Path, name: str, file: str, command: str, subject: str,
                       extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Add or replace one component in the manifest (creating it), recording its hash, command and ``extra``
    fields (a training chain's ``runs``); a replaced entry's ``KEPT_ON_REREGISTER`` fields carry over."""
    bundle_dir.mkdir(parents=True, exist_ok=True)
    path = bundle_dir / MANIFEST
    manifest = (json.loads(path.read_text()) if path.is_file()
                else {"schema_version": SCHEMA_VERSION, "subject": subject, "components": {}})
    manifest["subject"] = subject
    manifest["created_by"] = command if not manifest.get("created_by") else manifest["created_by"]
    target = bundle_dir / file
    kept = {k: v for k, v in manifest["components"].get(name, {}).items() if k in KEPT_ON_REREGISTER}
    manifest["components"][name] = {
        "file": file, "sha256": sha256_file(target), "bytes": target.stat().st_size, "command": command,
        **kept, **(extra or {}),
    }
    manifest["components"] = dict(sorted(manifest["components"].items()))
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def append_to_component(bundle_dir: Path, name: str, key: str, item: dict[str, Any]) -> bool:
    """Append ``item`` to the list ``key`` of a registered component's manifest entry, its file, hash and
    command untouched (a training run that was not adopted); False when the component is not registered."""
    path = bundle_dir / MANIFEST
    manifest = json.loads(path.read_text()) if path.is_file() else {}
    entry = manifest.get("components", {}).get(name)
    if entry is None:
        return False
    entry.setdefault(key, []).append(item)
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return True


@dataclass
class AvatarBundle:
    root: Path
    manifest: dict[str, Any]

    @classmethod
    def open(cls, avatar: str | Path, verify: bool = True) -> AvatarBundle:
        root = resolve_bundle_dir(avatar)
        path = root / MANIFEST
        if not path.is_file():
            raise BundleError(f"{root} is not an avatar bundle: no {MANIFEST}")
        try:
            manifest = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise BundleError(f"{path} is not valid JSON: {exc}") from None
        version = manifest.get("schema_version")
        if not isinstance(version, int) or version > SCHEMA_VERSION or version < 1:
            raise BundleError(f"{path}: unsupported schema_version {version!r} (this egoavatar reads {SCHEMA_VERSION})")
        if not isinstance(manifest.get("components"), dict):
            raise BundleError(f"{path}: no components table")
        bundle = cls(root, manifest)
        if verify:
            bundle.verify()
        return bundle

    @property
    def subject(self) -> str:
        return self.manifest["subject"]

    def verify(self) -> None:
        for name, comp in self.manifest["components"].items():
            p = self.root / comp["file"]
            if not p.is_file():
                raise BundleError(f"bundle {self.root}: component {name!r} file {comp['file']} is missing")
            digest = sha256_file(p)
            if digest != comp["sha256"]:
                raise BundleError(
                    f"bundle {self.root}: component {name!r} ({comp['file']}) has sha256 {digest[:12]}…, "
                    f"manifest says {comp['sha256'][:12]}…; rebuild it with: {comp.get('command', '?')}"
                )

    def path(self, component: str) -> Path:
        try:
            return self.root / self.manifest["components"][component]["file"]
        except KeyError:
            raise BundleError(
                f"bundle {self.root} has no component {component!r} "
                f"(has: {', '.join(self.manifest['components'])})"
            ) from None

    def character(self) -> Character:
        return Character.load(self.path("character"))
