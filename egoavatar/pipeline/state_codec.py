"""A data-only codec for per-session stage state kept in Redis (no pickle: decoding never runs code).

A state is a tree of None, bool, int, float, str, lists, tuples, dicts (any JSON-able keys, int keys
included, as torch optimiser state dicts have), numpy arrays, torch tensors and registered state
dataclasses. The blob is ``MAGIC | len(header) (4 bytes, little endian) | JSON header | .npz of the
arrays`` (numpy's format, read with ``allow_pickle=False``). Anything else is refused when encoding
(``TypeError``) and when decoding (``StateFormatError``): the worker then starts the session afresh.
"""

from __future__ import annotations

import dataclasses
import io
import json
import struct
import zipfile
from typing import Any

import numpy as np

MAGIC = b"EGST1"
_TYPES: dict[str, type] = {}  # registered state dataclasses by name


class StateFormatError(ValueError):
    """A blob that is not an egoavatar session state (another version's format, pickle, garbage)."""


def register(cls: type) -> type:
    """Allow a dataclass in session states (class decorator)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls.__name__} is not a dataclass")
    _TYPES[cls.__name__] = cls
    return cls


def encode(state: Any) -> bytes:
    arrays: list[np.ndarray] = []

    def enc(x: Any) -> Any:
        if x is None or isinstance(x, (bool, str)):
            return x
        if isinstance(x, (int, np.integer)):
            return int(x)
        if isinstance(x, (float, np.floating)):
            return float(x) if np.isfinite(x) else {"f": repr(float(x))}  # JSON has no nan/inf
        if isinstance(x, np.ndarray):
            if x.dtype.hasobject:
                raise TypeError("object arrays cannot be stored in a session state")
            arrays.append(x)
            return {"nd": len(arrays) - 1}
        if type(x).__module__.startswith("torch") and hasattr(x, "detach"):
            arrays.append(x.detach().cpu().numpy())
            return {"pt": len(arrays) - 1}
        if isinstance(x, (list, tuple)):
            return {"list" if isinstance(x, list) else "tuple": [enc(v) for v in x]}
        if isinstance(x, dict):
            return {"dict": [[enc(k), enc(v)] for k, v in x.items()]}
        if dataclasses.is_dataclass(x) and _TYPES.get(type(x).__name__) is type(x):
            return {"dc": type(x).__name__,
                    "fields": {f.name: enc(getattr(x, f.name)) for f in dataclasses.fields(x)}}
        raise TypeError(f"{type(x).__name__} cannot be stored in a session state (register dataclasses)")

    header = json.dumps(enc(state), allow_nan=False).encode()
    buf = io.BytesIO()
    np.savez(buf, *arrays)
    return MAGIC + struct.pack("<I", len(header)) + header + buf.getvalue()


def decode(blob: bytes) -> Any:
    if not blob.startswith(MAGIC) or len(blob) < len(MAGIC) + 4:
        raise StateFormatError("not an egoavatar session state (unknown format or written by another version)")
    (n,) = struct.unpack_from("<I", blob, len(MAGIC))
    start = len(MAGIC) + 4
    try:
        tree = json.loads(blob[start:start + n])
        with np.load(io.BytesIO(blob[start + n:]), allow_pickle=False) as z:
            arrays = [z[f"arr_{i}"] for i in range(len(z.files))]
    except (ValueError, OSError, KeyError, UnicodeDecodeError, zipfile.BadZipFile, EOFError) as exc:
        raise StateFormatError(f"corrupt session state: {exc}") from None

    def dec(x: Any) -> Any:
        if x is None or isinstance(x, (bool, int, float, str)):
            return x
        if not isinstance(x, dict) or len(x) not in (1, 2):
            raise StateFormatError(f"corrupt session state node {str(x)[:60]}")
        (key, val), *rest = x.items()
        if key == "f":
            return float(val)
        if key == "nd":
            return arrays[val]
        if key == "pt":
            import torch

            return torch.from_numpy(np.array(arrays[val]))
        if key == "list":
            return [dec(v) for v in val]
        if key == "tuple":
            return tuple(dec(v) for v in val)
        if key == "dict":
            return {dec(k): dec(v) for k, v in val}
        if key == "dc" and rest and rest[0][0] == "fields":
            cls = _TYPES.get(val)
            if cls is None:
                raise StateFormatError(f"session state holds an unknown type {val!r}")
            return cls(**{k: dec(v) for k, v in rest[0][1].items()})
        raise StateFormatError(f"corrupt session state node {str(x)[:60]}")

    try:
        return dec(tree)
    except (IndexError, TypeError) as exc:
        raise StateFormatError(f"corrupt session state: {exc}") from None
