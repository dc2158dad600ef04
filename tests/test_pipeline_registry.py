"""The stage registry is the one description of a stage: the stage objects, the transport, the services and the
settings read it (issue #21)."""

from __future__ import annotations

from dataclasses import fields

import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from egoavatar.errors import InvalidInputError
from egoavatar.pipeline import registry, transport
from egoavatar.pipeline.stage import PassThrough
from egoavatar.pipeline.stages import GeometryStage, IKStage, PoseStage, RenderStage, make_stage
from egoavatar.pipeline.worker import WorkerConfig
from egoavatar.splatting import kernel_parallelism, set_kernel_parallelism
from egoavatar.v1 import egoavatar_pb2_grpc as pbg
from services.stage import SERVICERS, ServiceSettings


def test_the_stage_objects_and_the_transport_follow_the_registry():
    for cls, spec in zip((PoseStage, IKStage, GeometryStage, RenderStage), registry.STAGES, strict=True):
        assert (cls.name, cls.stateful, cls.input_type, cls.output_type) == \
            (spec.name, spec.stateful, spec.input_type, spec.output_type)
        p = PassThrough.of(spec.name)
        assert (p.name, p.stateful, p.input_type, p.output_type) == (cls.name, cls.stateful, cls.input_type,
                                                                     cls.output_type)
    assert set(transport.STATEFUL) == {s.name for s in registry.STAGES if s.stateful} == {"ik", "geometry"}
    assert registry.STAGE_ORDER == ("pose", "ik", "geometry", "render")
    assert [registry.next_stage(n) for n in registry.STAGE_ORDER] == ["ik", "geometry", "render", None]
    with pytest.raises(InvalidInputError, match="unknown stage"):
        registry.stage_spec("nope")


def test_every_stage_has_a_named_servicer_with_its_two_rpcs():
    for spec in registry.STAGES:
        cls = SERVICERS[spec.service]
        assert issubclass(cls, getattr(pbg, f"{spec.service}Servicer"))
        servicer = cls(type("Core", (), {"_one": lambda *a: "one", "_many": lambda *a: "many"})())
        assert getattr(servicer, spec.unary)() == "one" and getattr(servicer, spec.streaming)() == "many"
    assert len({s.grpc_port for s in registry.STAGES}) == len(registry.STAGES)


def test_the_service_settings_carry_every_worker_setting():
    """A WorkerConfig field is configurable as EGOAVATAR_<FIELD>; the services read fewer entries per step."""
    settings = ServiceSettings()
    worker = settings.worker_config()
    for f in fields(WorkerConfig):
        assert f.name in ServiceSettings.model_fields, f.name
        expected = 8 if f.name == "batch" else getattr(WorkerConfig(), f.name)
        assert getattr(worker, f.name) == expected, f.name
    assert ServiceSettings(lease_ms=1234).worker_config().lease_ms == 1234


def test_the_lru_keeps_the_most_recently_used_and_loads_once():
    from egoavatar.lru import LRU

    loads = []
    cache = LRU(2)
    for key in ("a", "b", "a", "c"):  # "b" is the least recently used when "c" arrives
        cache.get_or_load(key, lambda k: loads.append(k) or k.upper())
    assert list(cache) == ["a", "c"] and loads == ["a", "b", "c"] and cache["a"] == "A"
    assert cache.get("b", "gone") == "gone" and "b" not in cache and len(cache) == 2


def test_a_process_that_makes_stages_runs_numpys_blas_and_the_splatting_kernels_on_one_thread():
    """Issue #25: a second BLAS or numba thread competes with ONNX Runtime and the other stages for two cores."""
    set_kernel_parallelism(True)  # as a process starts (earlier tests in this one may have made stages)
    with threadpool_limits(2, user_api="blas"):  # as numpy starts on this machine; restored afterwards
        blas = [i for i in threadpool_info() if i["user_api"] == "blas"]
        assert blas and all(i["num_threads"] == 2 for i in blas) and kernel_parallelism()
        try:
            assert isinstance(make_stage("pose", max_avatars=1), PoseStage)
            assert all(i["num_threads"] == 1 for i in threadpool_info() if i["user_api"] == "blas")
            assert not kernel_parallelism()
        finally:
            set_kernel_parallelism(True)
