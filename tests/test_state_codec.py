"""Session states in Redis are plain data: round trips of the real stage states, and refusal of anything else."""

from __future__ import annotations

import pickle
from dataclasses import fields

import numpy as np
import pytest
import torch

from egoavatar.ik_solver import IKSession, IKSessionState
from egoavatar.pipeline import state_codec
from egoavatar.pipeline.stages import GeometryState, IKState


def test_ik_state_round_trips():
    st = IKState(IKSessionState(np.linspace(0, 1, 54), np.full(54, 0.5), np.arange(75.0).reshape(25, 3), 2))
    back = state_codec.decode(state_codec.encode(st))
    assert isinstance(back, IKState) and back.session.jump_count == 2 and back.session.theta.dtype == np.float64
    for f in ("theta", "velocity", "keypoints"):
        np.testing.assert_array_equal(getattr(back.session, f), getattr(st.session, f))
    assert state_codec.decode(state_codec.encode(IKState())).session is None


def test_an_ik_session_state_holds_every_session_field():
    """``IKSession.state()`` is what the pipeline keeps: a field added to the session must be in it."""
    session = {f.name for f in fields(IKSession)} - {"solver"}
    assert session == {f.name for f in fields(IKSessionState)}


def test_a_real_ego_deformer_state_round_trips():
    mlp = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.BatchNorm1d(8), torch.nn.ReLU(), torch.nn.Linear(8, 3))
    opt = torch.optim.Adam(mlp.parameters(), lr=1e-3, weight_decay=1e-4)
    mlp(torch.randn(16, 3)).square().sum().backward()
    opt.step()
    refine = {"mlp": mlp.state_dict(), "opt": opt.state_dict(), "filter": np.ones((5, 3), np.float32), "frames": 7}
    st = GeometryState([np.zeros(54, np.float32)] * 3, refine)
    back = state_codec.decode(state_codec.encode(st))
    assert len(back.history) == 3 and back.refine["frames"] == 7
    mlp2 = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.BatchNorm1d(8), torch.nn.ReLU(), torch.nn.Linear(8, 3))
    mlp2.load_state_dict(back.refine["mlp"])
    opt2 = torch.optim.Adam(mlp2.parameters(), lr=1e-3, weight_decay=1e-4)
    opt2.load_state_dict(back.refine["opt"])  # int keys, tuples (betas) and tensor steps survive
    assert opt2.state_dict()["param_groups"][0]["betas"] == (0.9, 0.999)
    for k, v in mlp.state_dict().items():
        torch.testing.assert_close(mlp2.state_dict()[k], v, rtol=0, atol=0)
    assert back.refine["filter"].dtype == np.float32


def test_arrays_of_every_shape_and_kind_round_trip():
    tree = {"scalar": np.array(3.0), "step": torch.tensor(7.0), "empty": np.zeros((0, 3), np.float32),
            "bool": np.array([True, False]), "big_endian": np.arange(3, dtype=">i4"), "u8": np.arange(5, dtype=np.uint8),
            "strided": np.arange(12.0).reshape(3, 4)[:, ::2]}
    back = state_codec.decode(state_codec.encode(tree))
    for k, v in tree.items():
        got = back[k].numpy() if isinstance(back[k], torch.Tensor) else back[k]
        want = v.numpy() if isinstance(v, torch.Tensor) else v
        assert got.shape == want.shape and got.dtype == want.dtype, k  # a 0-d tensor (Adam's step) stays 0-d
        np.testing.assert_array_equal(got, want)
    assert isinstance(back["step"], torch.Tensor)


def test_non_finite_floats_and_nested_containers():
    st = {"a": [1, 2.5, float("nan"), float("-inf")], 3: (None, True, "x")}
    back = state_codec.decode(state_codec.encode(st))
    assert back[3] == (None, True, "x") and back["a"][:2] == [1, 2.5]
    assert np.isnan(back["a"][2]) and back["a"][3] == float("-inf")


class Unregistered:
    pass


def test_refuses_what_it_cannot_store_or_read():
    with pytest.raises(TypeError, match="Unregistered"):
        state_codec.encode({"x": Unregistered()})
    with pytest.raises(TypeError, match="object arrays"):
        state_codec.encode(np.array([object()]))
    # a pickle (an earlier version's state, or a hostile one) is never unpickled
    with pytest.raises(state_codec.StateFormatError, match="not an egoavatar session state"):
        state_codec.decode(pickle.dumps(IKState()))
    blob = state_codec.encode(IKState(IKSessionState(np.zeros(54))))
    with pytest.raises(state_codec.StateFormatError):
        state_codec.decode(blob[:-20])  # truncated
    bad = blob.replace(b'"IKState"', b'"OsState"')
    with pytest.raises(state_codec.StateFormatError, match="unknown type"):
        state_codec.decode(bad)


def _v1_blob(tree: dict, arrays: list[np.ndarray]) -> bytes:
    """A blob as earlier versions wrote it: the JSON tree, then the arrays as an .npz."""
    import io
    import json
    import struct

    buf = io.BytesIO()
    np.savez(buf, *arrays)
    header = json.dumps(tree).encode()
    return state_codec.MAGIC_V1 + struct.pack("<I", len(header)) + header + buf.getvalue()


def test_an_earlier_versions_state_still_decodes():
    blob = _v1_blob({"dict": [["theta", {"nd": 0}], ["step", {"pt": 1}]]}, [np.arange(54.0), np.array(3)])
    back = state_codec.decode(blob)
    np.testing.assert_array_equal(back["theta"], np.arange(54.0))
    assert isinstance(back["step"], torch.Tensor) and int(back["step"]) == 3


def test_the_array_table_is_checked_before_any_byte_is_read():
    import json
    import struct

    blob = state_codec.encode({"a": np.arange(6, dtype=np.float32).reshape(2, 3)})
    n = struct.unpack_from("<I", blob, len(state_codec.MAGIC))[0]
    start = len(state_codec.MAGIC) + 4
    header, payload = json.loads(blob[start:start + n]), blob[start + n:]
    np.testing.assert_array_equal(state_codec.decode(blob)["a"], np.arange(6, dtype=np.float32).reshape(2, 3))

    def forged(table) -> bytes:
        h = json.dumps({"tree": header["tree"], "arrays": table}).encode()
        return state_codec.MAGIC + struct.pack("<I", len(h)) + h + payload

    for table, match in (([["|O", [2, 3], 0]], "object"), ([["<f4", [2, 30], 0]], "past the end"),
                         ([["<f4", [2, -3], 0]], "array entry"), ([["no such dtype", [6], 0]], "dtype"),
                         ("arrays", "array table")):
        with pytest.raises(state_codec.StateFormatError, match=match):
            state_codec.decode(forged(table))
