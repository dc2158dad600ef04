"""A data-only codec for per-session stage state kept in Redis (no pickle: decoding never runs code).

A state is a tree of None, bool, int, float, str, lists, tuples, dicts (any JSON-able keys, int keys
included, as torch optimiser state dicts have), numpy arrays, torch tensors and registered state
dataclasses. The blob is ``MAGIC | len(header) (4 bytes, little endian) | JSON header | the arrays' bytes``,
the header holding the tree and each array's dtype (booleans and numbers only), shape and offset; the
bytes are only ever read as those arrays. Blobs of the previous format (``MAGIC_V1``: the arrays as an
``.npz``, read with ``allow_pickle=False``) still decode, so an upgraded worker continues the sessions of
an older one. Anything else is refused when encoding (``TypeError``) and when decoding
(``StateFormatError``): the worker then starts the session afresh.
"""

from __future__ import annotations

import dataclasses
import io
import json
import struct
import zipfile
from typing import Any

import numpy as np

MAGIC = b"EGST2"
MAGIC_V1 = b"EGST1"  # the arrays as an .npz (earlier versions; decoded, never written)
_ALIGN = 16  # each array's bytes start at a multiple of this in the payload
_KINDS = "biufc"  # the dtype kinds a state may hold: bool, signed and unsigned integers, floats, complex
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

    tree = enc(state)
    table, chunks, offset = [], [], 0
    for a in arrays:
        a = np.asarray(a, order="C")  # (np.ascontiguousarray would make a 0-d array 1-d)
        if a.dtype.kind not in _KINDS:
            raise TypeError(f"{a.dtype} arrays cannot be stored in a session state")
        pad = -offset % _ALIGN
        chunks += [b"\0" * pad, a.tobytes()]
        offset += pad
        table.append([a.dtype.str, list(a.shape), offset])
        offset += a.nbytes
    header = json.dumps({"tree": tree, "arrays": table}, allow_nan=False).encode()
    return MAGIC + struct.pack("<I", len(header)) + header + b"".join(chunks)


def _raw_arrays(table: Any, payload: bytes) -> list[np.ndarray]:
    """The arrays of a ``MAGIC`` blob's payload from its header's table (dtype, shape, offset), each checked."""
    if not isinstance(table, list):
        raise StateFormatError("corrupt session state: no array table")
    out = []
    for row in table:
        if not (isinstance(row, list) and len(row) == 3 and isinstance(row[0], str) and isinstance(row[1], list)
                and all(isinstance(n, int) and n >= 0 for n in row[1]) and isinstance(row[2], int) and row[2] >= 0):
            raise StateFormatError(f"corrupt session state array entry {str(row)[:60]}")
        try:
            dtype = np.dtype(row[0])
        except TypeError:
            raise StateFormatError(f"session state holds an unknown dtype {row[0][:20]!r}") from None
        if dtype.kind not in _KINDS:
            raise StateFormatError(f"session state holds {dtype} arrays")
        count = int(np.prod(row[1], dtype=np.int64))
        if row[2] + count * dtype.itemsize > len(payload):
            raise StateFormatError("corrupt session state: an array runs past the end")
        out.append(np.frombuffer(payload, dtype, count, row[2]).reshape(tuple(row[1])).copy())
    return out


def decode(blob: bytes) -> Any:
    v1 = blob.startswith(MAGIC_V1)
    if not (blob.startswith(MAGIC) or v1) or len(blob) < len(MAGIC) + 4:
        raise StateFormatError("not an egoavatar session state (unknown format or written by another version)")
    (n,) = struct.unpack_from("<I", blob, len(MAGIC))
    start = len(MAGIC) + 4
    try:
        header = json.loads(blob[start:start + n])
        if v1:
            tree = header
            with np.load(io.BytesIO(blob[start + n:]), allow_pickle=False) as z:
                arrays = [z[f"arr_{i}"] for i in range(len(z.files))]
        else:
            if not isinstance(header, dict) or set(header) != {"tree", "arrays"}:
                raise StateFormatError("corrupt session state: bad header")
            tree, arrays = header["tree"], _raw_arrays(header["arrays"], blob[start + n:])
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
