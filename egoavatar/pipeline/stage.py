"""The stage contract: one object per paper stage, one method from input message to output message.

The same objects run in-process (``egoavatar run``) and inside the services (``worker.py``). A
stage is stateless, or stateful per session: then ``process`` takes and returns the session's
state, plain data (``state_codec``: arrays, tensors, containers, registered dataclasses; never
pickle) that the transport keeps in Redis so that any replica can continue a session after a crash.
"""

from __future__ import annotations

from typing import Any, ClassVar

from egoavatar.character.skeleton import NUM_DOF
from egoavatar.pipeline import state_codec
from egoavatar.pipeline.registry import stage_spec
from egoavatar.v1 import egoavatar_pb2 as pb


class Stage:
    """Base class of the four pipeline stages (and of the pass-through used to measure transport)."""

    name: ClassVar[str] = "stage"
    stateful: ClassVar[bool] = False
    input_type: ClassVar[type] = pb.EgoFrame
    output_type: ClassVar[type] = pb.PoseDetections

    def __init_subclass__(cls, stage: str | None = None, **kwargs):
        """``class PoseStage(Stage, stage="pose")``: name, wire types and statefulness from the registry."""
        super().__init_subclass__(**kwargs)
        if stage is not None:
            spec = stage_spec(stage)
            cls.name, cls.stateful, cls.input_type, cls.output_type = (spec.name, spec.stateful, spec.input_type,
                                                                        spec.output_type)

    def process(self, msg: Any, state: Any | None) -> tuple[Any, Any | None]:
        """(input message, session state or None) -> (output message, new state)."""
        raise NotImplementedError

    def lookahead(self, msg: Any) -> int | None:
        """How many of the session's next input messages this stateful stage wants to see with ``msg`` (None: it
        does not read ahead here; 0: it does, but the stream ends with ``msg``). A runner that can show them
        calls ``process_ahead``; one that cannot calls ``process``, and the stage does without (the ik stage:
        the windowed MotionPrior for uploads, the causal one otherwise)."""
        return None

    def process_ahead(self, msg: Any, state: Any | None, future: list) -> tuple[Any, Any | None]:
        """``process`` with the next ``lookahead(msg)`` input messages of the session (fewer only where the
        stream ends; None for a frame that failed upstream or never came)."""
        return self.process(msg, state)

    def ready(self) -> bool:
        """Models loaded and usable (readiness probe)."""
        return True

    # state (de)serialisation; stages with big states may override
    def dump_state(self, state: Any) -> bytes:
        return state_codec.encode(state)

    def load_state(self, blob: bytes | None) -> Any | None:
        return None if not blob else state_codec.decode(blob)


class PassThrough(Stage):
    """Forwards a frame unchanged as the next stage's message type (transport overhead runs, tests).

    For a stateful pass-through, the state is the last sequence number it saw: the transport's
    in-order guarantee is then checkable (``process`` raises if a session's frames arrive out of order;
    gaps are fine: frames that failed upstream reach it as errors, not through ``process``).
    """

    def __init__(self, name: str, input_type: type, output_type: type, stateful: bool = False, work_s: float = 0.0):
        self.name, self.input_type, self.output_type, self.stateful = name, input_type, output_type, stateful
        self.work_s = work_s

    @classmethod
    def of(cls, name: str, work_s: float = 0.0) -> PassThrough:
        """A pass-through in the place of the registry's stage ``name`` (its types, whether it is stateful)."""
        spec = stage_spec(name)
        return cls(spec.name, spec.input_type, spec.output_type, spec.stateful, work_s)

    def process(self, msg, state):
        import time

        if self.work_s:
            time.sleep(self.work_s)
        if self.stateful and state is not None and msg.header.seq <= state:
            raise RuntimeError(f"out of order: got seq {msg.header.seq} after {state}")
        out = self.output_type()
        out.header.CopyFrom(msg.header)
        if self.output_type is pb.RenderedFrame:
            out.theta[:] = [0.0] * NUM_DOF  # a real, decodable image per requested view (grey)
            import cv2
            import numpy as np

            views = list(msg.header.views) or [pb.VirtualCamera(name="front", width=64, height=64)]
            for v in views:
                w, h = max(8, v.width or 64), max(8, v.height or 64)
                img = np.full((h, w, 3), 96 + (msg.header.seq * 7) % 64, np.uint8)
                _, jpg = cv2.imencode(".jpg", img)
                out.views.add(name=v.name or "view", image=jpg.tobytes(), encoding="jpeg", width=w, height=h)
        return out, (msg.header.seq if self.stateful else None)
