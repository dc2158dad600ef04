"""The one table of the pipeline's stages: name, order, wire types, whether a session's state is kept, the gRPC
service (name, default port, its two RPCs). Everything else (transport, worker, service, embedded pipeline,
gateway) reads it from here."""

from __future__ import annotations

from dataclasses import dataclass

from egoavatar.errors import InvalidInputError
from egoavatar.v1 import egoavatar_pb2 as pb


@dataclass(frozen=True)
class StageSpec:
    name: str
    input_type: type
    output_type: type
    stateful: bool  # per-session state, kept in Redis between frames (partitioned streams)
    service: str  # the gRPC service, ``egoavatar.v1.<service>``
    grpc_port: int  # its default port
    unary: str  # the RPC of one frame
    streaming: str  # the RPC of a stream of frames

    @property
    def service_name(self) -> str:
        return f"egoavatar.v1.{self.service}"


STAGES: tuple[StageSpec, ...] = (
    StageSpec("pose", pb.EgoFrame, pb.PoseDetections, False, "PoseDetection", 50061, "Detect", "DetectStream"),
    StageSpec("ik", pb.PoseDetections, pb.Motion, True, "IKSolving", 50062, "Solve", "SolveStream"),
    StageSpec("geometry", pb.Motion, pb.DeformedMesh, True, "Geometry", 50063, "Deform", "DeformStream"),
    StageSpec("render", pb.DeformedMesh, pb.RenderedFrame, False, "Rendering", 50064, "Render", "RenderStream"),
)
STAGE_ORDER = tuple(s.name for s in STAGES)
STAGE_TYPES: dict[str, tuple[type, type]] = {s.name: (s.input_type, s.output_type) for s in STAGES}
STATEFUL = frozenset(s.name for s in STAGES if s.stateful)
_BY_NAME = {s.name: s for s in STAGES}


def stage_spec(name: str) -> StageSpec:
    """The registry's entry of stage ``name``; a clear error for an unknown one."""
    if name not in _BY_NAME:
        raise InvalidInputError(f"unknown stage {name!r}; known: {', '.join(STAGE_ORDER)}")
    return _BY_NAME[name]


def next_stage(name: str) -> str | None:
    """The stage after ``name`` in the pipeline (None after the last)."""
    i = STAGE_ORDER.index(stage_spec(name).name)
    return STAGE_ORDER[i + 1] if i + 1 < len(STAGE_ORDER) else None
