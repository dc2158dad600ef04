"""Deployment files without Docker or kubectl: the compose file's structure, and the Kubernetes kustomizations
rendered by a small Python kustomize (resources, components, namespace, labels, images, strategic-merge and
JSON 6902 patches) and checked object by object."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest
import redis
import yaml

from egoavatar.pipeline.transport import RedisBus

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
STAGES = ("pose", "ik", "geometry", "render")
SERVICES = (*STAGES, "gateway")
SECRET_KEYS = ("REDIS_PASSWORD", "EGOAVATAR_TOKENS")  # what deploy/README.md tells the operator to create


# ---------------------------------------------------------------------------------------------- a small kustomize
def _docs(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d]


def merge(base: dict, patch: dict) -> dict:
    """Strategic merge as kustomize does it for our objects: maps merge, lists of named maps merge by name."""
    for k, v in patch.items():
        if v is None:
            base.pop(k, None)
        elif isinstance(v, dict) and isinstance(base.get(k), dict):
            merge(base[k], v)
        elif (isinstance(v, list) and isinstance(base.get(k), list) and v
              and all(isinstance(x, dict) and "name" in x for x in v + base[k])):
            for item in v:
                match = next((b for b in base[k] if b["name"] == item["name"]), None)
                if match is None:
                    base[k].append(copy.deepcopy(item))
                else:
                    merge(match, item)
        else:
            base[k] = copy.deepcopy(v)
    return base


def json6902(obj: dict, ops: list[dict]) -> dict:
    for op in ops:
        *parents, last = [p.replace("~1", "/").replace("~0", "~") for p in op["path"].lstrip("/").split("/")]
        node = obj
        for p in parents:
            node = node[int(p)] if isinstance(node, list) else node[p]
        key = int(last) if isinstance(node, list) and last != "-" else last
        if op["op"] == "remove":
            del node[key]
        elif op["op"] == "add" and isinstance(node, list):
            node.append(op["value"]) if key == "-" else node.insert(key, op["value"])
        elif op["op"] in ("add", "replace"):
            if op["op"] == "replace" and (key not in node if isinstance(node, dict) else key >= len(node)):
                raise KeyError(f"replace of a missing path {op['path']}")
            node[key] = copy.deepcopy(op["value"])
        else:
            raise ValueError(f"unsupported op {op['op']}")
    return obj


def _selected(obj: dict, target: dict) -> bool:
    if "kind" in target and obj["kind"] != target["kind"]:
        return False
    if "name" in target and obj["metadata"]["name"] != target["name"]:
        return False
    labels = obj["metadata"].get("labels", {})
    for term in filter(None, (target.get("labelSelector") or "").split(",")):
        k, _, v = term.partition("=")
        if labels.get(k.strip()) != v.strip():
            return False
    return True


def _patch(objs: list[dict], spec: dict, here: Path) -> None:
    docs = _docs(here / spec["path"]) if "path" in spec else [d for d in yaml.safe_load_all(spec["patch"]) if d]
    if len(docs) == 1 and isinstance(docs[0], list):  # JSON 6902: a list of operations on the target
        hits = [o for o in objs if _selected(o, spec["target"])]
        assert hits, f"patch target {spec['target']} matches nothing"
        for o in hits:
            json6902(o, docs[0])
        return
    for doc in docs:  # strategic merge: the target is the patch's own kind and name unless given
        target = spec.get("target") or {"kind": doc["kind"], "name": doc["metadata"]["name"]}
        hits = [o for o in objs if _selected(o, target)]
        assert hits, f"patch {spec} matches nothing"
        for o in hits:
            merge(o, {k: v for k, v in doc.items() if k not in ("apiVersion", "kind", "metadata")})


def _labels(objs: list[dict], k: dict) -> None:
    for group in k.get("labels", []):
        for o in objs:
            o["metadata"].setdefault("labels", {}).update(group["pairs"])
            if group.get("includeTemplates") and "template" in o.get("spec", {}):
                o["spec"]["template"]["metadata"].setdefault("labels", {}).update(group["pairs"])


def build(path: Path) -> list[dict]:
    """`kustomize build path` for the features our kustomizations use."""
    k = yaml.safe_load((path / "kustomization.yaml").read_text())
    objs: list[dict] = []
    for r in k.get("resources", []):
        p = (path / r).resolve()
        objs += build(p) if p.is_dir() else _docs(p)
    for c in k.get("components", []):
        comp = (path / c).resolve()
        ck = yaml.safe_load((comp / "kustomization.yaml").read_text())
        assert ck["kind"] == "Component"
        added = [d for r in ck.get("resources", []) for d in _docs(comp / r)]
        _labels(added, ck)
        objs += added
        for spec in ck.get("patches", []):
            _patch(objs, spec, comp)
    for spec in k.get("patches", []):
        _patch(objs, spec, path)
    _labels(objs, k)
    if "namespace" in k:
        for o in objs:
            o["metadata"]["namespace"] = k["namespace"]
    for img in k.get("images", []):
        for o in objs:
            for c in o.get("spec", {}).get("template", {}).get("spec", {}).get("containers", []):
                name = c["image"].rsplit(":", 1)[0] if ":" in c["image"].split("/")[-1] else c["image"]
                if name == img["name"]:
                    c["image"] = f"{img.get('newName', name)}:{img.get('newTag', 'latest')}"
    keys = [(o["kind"], o["metadata"]["name"]) for o in objs]
    assert len(keys) == len(set(keys)), f"duplicate objects: {keys}"
    return objs


def test_the_kustomize_renderer_itself():
    base = {"spec": {"containers": [{"name": "a", "image": "x", "env": [{"name": "A", "value": "1"}]}], "n": 1}}
    merge(base, {"spec": {"containers": [{"name": "a", "env": [{"name": "B", "value": "2"}]}, {"name": "b"}], "n": 2}})
    assert [e["name"] for e in base["spec"]["containers"][0]["env"]] == ["A", "B"]
    assert base["spec"]["n"] == 2 and [c["name"] for c in base["spec"]["containers"]] == ["a", "b"]
    json6902(base, [{"op": "replace", "path": "/spec/containers/0/image", "value": "y"},
                    {"op": "remove", "path": "/spec/containers/1"}, {"op": "add", "path": "/spec/m", "value": 3}])
    assert base["spec"]["containers"][0]["image"] == "y" and len(base["spec"]["containers"]) == 1 and base["spec"]["m"] == 3
    with pytest.raises(KeyError):
        json6902(base, [{"op": "replace", "path": "/spec/missing", "value": 1}])


# ---------------------------------------------------------------------------------------------- Kubernetes
def by(objs: list[dict], kind: str) -> dict[str, dict]:
    return {o["metadata"]["name"]: o for o in objs if o["kind"] == kind}


@pytest.fixture(scope="module", params=["dev", "production"])
def overlay(request) -> tuple[str, list[dict]]:
    return request.param, build(DEPLOY / "overlays" / request.param)


def test_every_deployment_is_probed_bounded_and_locked_down(overlay):
    name, objs = overlay
    deps = by(objs, "Deployment")
    assert set(deps) == {*SERVICES, "redis"}
    secrets, configs = by(objs, "Secret"), by(objs, "ConfigMap")
    accounts, claims = by(objs, "ServiceAccount"), by(objs, "PersistentVolumeClaim")
    for dname, d in deps.items():
        pod = d["spec"]["template"]["spec"]
        assert d["spec"]["selector"]["matchLabels"].items() <= d["spec"]["template"]["metadata"]["labels"].items()
        assert pod["securityContext"]["runAsNonRoot"] is True and pod["securityContext"]["runAsUser"] > 0, dname
        assert pod["automountServiceAccountToken"] is False and pod["serviceAccountName"] in accounts
        for c in pod["containers"]:
            sc = c["securityContext"]
            assert sc["readOnlyRootFilesystem"] is True and sc["allowPrivilegeEscalation"] is False, dname
            assert sc["capabilities"]["drop"] == ["ALL"]
            for part in ("requests", "limits"):
                assert {"cpu", "memory"} <= set(c["resources"][part]), (dname, part)
            assert c["readinessProbe"] and c["livenessProbe"], dname
            ports = {p["containerPort"] for p in c["ports"]}
            if dname != "redis":  # our services: gRPC health probes on a port they listen on
                for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
                    assert c[probe]["grpc"]["port"] in ports, (dname, probe)
                assert c["image"].split(":")[-1] not in ("", "latest") and ":" in c["image"]
            for ref in c.get("envFrom", []):
                assert ref["configMapRef"]["name"] in configs
            for e in c.get("env", []):
                if "valueFrom" in e:
                    ref = e["valueFrom"]["secretKeyRef"]
                    assert ref["name"] == "egoavatar-secrets" and ref["key"] in SECRET_KEYS, (dname, ref)
                    if name == "dev":
                        assert ref["key"] in secrets[ref["name"]]["stringData"], (dname, ref)
            mounts = {m["name"] for m in c.get("volumeMounts", [])}
            assert mounts == {v["name"] for v in pod.get("volumes", [])}
        for v in pod.get("volumes", []):
            if "persistentVolumeClaim" in v:
                assert v["persistentVolumeClaim"]["claimName"] in claims
    # production renders no Secret: `kubectl apply -k` must never overwrite the operator's real one with placeholders
    assert set(secrets) == ({"egoavatar-secrets"} if name == "dev" else set())
    for o in objs:
        assert o["metadata"]["namespace"] == {"dev": "egoavatar-dev", "production": "egoavatar"}[name]
        assert o["metadata"]["labels"]["app.kubernetes.io/part-of"] == "egoavatar"


def test_services_select_their_pods_and_only_the_gateway_is_exposed(overlay):
    name, objs = overlay
    deps, svcs = by(objs, "Deployment"), by(objs, "Service")
    assert set(svcs) == {*SERVICES, "redis"}
    for sname, s in svcs.items():
        d = deps[sname]
        assert s["spec"]["selector"].items() <= d["spec"]["template"]["metadata"]["labels"].items()
        port_names = {p["name"] for c in d["spec"]["template"]["spec"]["containers"] for p in c["ports"]}
        assert {p["targetPort"] for p in s["spec"]["ports"]} <= port_names, sname
        expected = "LoadBalancer" if (sname == "gateway" and name == "production") else "ClusterIP"
        assert s["spec"]["type"] == expected, sname
    policies = by(objs, "NetworkPolicy")
    assert policies["default-deny-ingress"]["spec"]["podSelector"] == {}
    assert {p["port"] for p in policies["gateway-public"]["spec"]["ingress"][0]["ports"]} == {8000, 50051}


def test_kubernetes_commands_and_settings_match_compose(overlay):
    _, objs = overlay
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    deps = by(objs, "Deployment")
    config = next(iter(by(objs, "ConfigMap").values()))["data"]
    for svc in SERVICES:
        c = deps[svc]["spec"]["template"]["spec"]["containers"][0]
        assert c["command"] == compose[svc]["command"], svc
        env = {e["name"]: e.get("value") for e in c["env"]} | config
        assert "$(REDIS_PASSWORD)" in env["EGOAVATAR_REDIS_URL"]
        if svc in STAGES:
            assert env["EGOAVATAR_STAGE"] == svc and env["EGOAVATAR_GRPC_PORT"] == compose[svc]["environment"]["EGOAVATAR_GRPC_PORT"]
    redis_args = deps["redis"]["spec"]["template"]["spec"]["containers"][0]["args"]
    assert redis_args[redis_args.index("--requirepass") + 1] == "$(REDIS_PASSWORD)"


def test_production_overlay_autoscales_every_stage_on_its_stream_lag():
    objs = build(DEPLOY / "overlays" / "production")
    scaled, auth = by(objs, "ScaledObject"), by(objs, "TriggerAuthentication")
    assert set(scaled) == set(STAGES)
    bus = RedisBus(redis.Redis(), partitions=8)  # stream names from the transport itself (no connection made)
    for stage, so in scaled.items():
        assert so["spec"]["scaleTargetRef"]["name"] == stage
        triggers = so["spec"]["triggers"]
        assert {t["metadata"]["stream"] for t in triggers} == set(bus.all_streams(stage))  # uploads and live
        for t in triggers:
            assert t["type"] == "redis-streams" and t["metadata"]["consumerGroup"] == stage
            assert int(t["metadata"]["lagCount"]) > 0
            assert t["metadata"]["address"] == f"redis.{so['metadata']['namespace']}.svc.cluster.local:6379"
            ref = auth[t["authenticationRef"]["name"]]["spec"]["secretTargetRef"][0]
            assert ref == {"parameter": "password", "name": "egoavatar-secrets", "key": "REDIS_PASSWORD"}
        if stage in ("ik", "geometry"):  # a partition is leased by one replica at a time
            assert so["spec"]["maxReplicaCount"] <= bus.partitions
    deps = by(objs, "Deployment")
    for stage in ("geometry", "render"):
        c = deps[stage]["spec"]["template"]["spec"]["containers"][0]
        assert c["resources"]["limits"]["nvidia.com/gpu"] == "1" and c["resources"]["requests"]["cpu"] == "2"
        assert c["securityContext"]["readOnlyRootFilesystem"] is True  # the patch kept the rest
    assert deps["pose"]["spec"]["template"]["spec"]["containers"][0]["image"] == "registry.example.com/egoavatar:0.1.0"


def test_dev_overlay_is_small_and_model_free():
    objs = build(DEPLOY / "overlays" / "dev")
    assert not by(objs, "ScaledObject")
    config = by(objs, "ConfigMap")["egoavatar-config"]["data"]
    assert config["EGOAVATAR_PASSTHROUGH"] == "1" and config["EGOAVATAR_ENVIRONMENT"] == "development"
    assert config["EGOAVATAR_PARTITIONS"] == "8"  # the base's keys are kept
    for stage in STAGES:
        res = by(objs, "Deployment")[stage]["spec"]["template"]["spec"]["containers"][0]["resources"]
        assert res["requests"]["cpu"] == "100m"
    dev = by(objs, "Secret")["egoavatar-secrets"]["stringData"]
    assert dev["REDIS_PASSWORD"] == "change-me" and set(dev) == set(SECRET_KEYS)  # placeholders production refuses
    assert not by(build(DEPLOY / "base"), "Secret")


# ---------------------------------------------------------------------------------------------- compose
@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_compose_publishes_only_the_gateway(compose):
    services = compose["services"]
    assert {"redis", *SERVICES, "prometheus", "grafana"} <= set(services)
    published = {n for n, s in services.items() if s.get("ports") and "profiles" not in s}
    assert published == {"gateway"}
    assert [p.split(":")[-1] for p in services["gateway"]["ports"]] == ["8000", "50051"]
    for p in services["grafana"]["ports"]:  # monitoring profile: loopback only
        assert p.startswith("127.0.0.1:")
    assert compose["networks"]["internal"]["internal"] is True
    for n in ("redis", *STAGES, "prometheus"):
        assert services[n]["networks"] == ["internal"], n
    assert set(services["gateway"]["networks"]) == {"internal", "edge"}


def test_compose_services_are_locked_down_and_use_the_redis_password(compose):
    services = compose["services"]
    assert "--requirepass" in services["redis"]["command"]
    for n in SERVICES:
        s = services[n]
        assert s["read_only"] is True and not s["user"].startswith("0"), n
        assert "healthcheck" in s and "egoavatar.pipeline.healthcheck" in s["healthcheck"]["test"], n
        assert "${REDIS_PASSWORD" in s["environment"]["EGOAVATAR_REDIS_URL"], n
    gw = services["gateway"]
    for n in SERVICES:  # the one entry point (pyproject's egoavatar-service) and the service's own module
        assert services[n]["command"] == ["egoavatar-service", n], n
        assert (ROOT / "services" / n / "server.py").is_file(), n
    assert gw["environment"]["EGOAVATAR_ENVIRONMENT"] == "${EGOAVATAR_ENVIRONMENT:-production}"
    assert gw["environment"]["EGOAVATAR_TOKENS"] == "${EGOAVATAR_TOKENS:-}"
    assert gw["healthcheck"]["test"][-1] == gw["environment"]["EGOAVATAR_HEADSET_PORT"]
    for n in ("prometheus", "grafana"):
        assert services[n]["profiles"] == ["monitoring"]
        for v in services[n]["volumes"]:
            src = v.split(":")[0]
            assert not src.startswith("./") or (ROOT / src).exists(), v


def test_monitoring_scrapes_everything_and_the_dashboard_uses_real_metrics():
    prom = yaml.safe_load((DEPLOY / "monitoring" / "prometheus.yml").read_text())
    jobs = {j["job_name"]: j for j in prom["scrape_configs"]}
    assert jobs["gateway"]["dns_sd_configs"][0]["port"] == 8000
    assert set(jobs["stages"]["dns_sd_configs"][0]["names"]) == set(STAGES)
    import prometheus_client

    import egoavatar.pipeline.worker  # noqa: F401  # registers the stage metrics
    import services.gateway.core.metrics  # noqa: F401

    known = {m.name for m in prometheus_client.REGISTRY.collect()}
    dash = json.loads((DEPLOY / "monitoring" / "grafana" / "egoavatar.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p["targets"]]
    used = {re.sub(r"_(bucket|total|count|sum)$", "", m) for e in exprs for m in re.findall(r"egoavatar_[a-z_]+", e)}
    assert used and used <= known, used - known
    assert {"egoavatar_stream_lag", "egoavatar_stage_seconds", "egoavatar_gateway_live_latency_seconds"} <= used


def test_dockerfile_python_matches_the_package():
    """The image's Python (and the documented CUDA variant's) satisfies pyproject's requires-python."""
    import re
    import tomllib

    from packaging.specifiers import SpecifierSet

    root = Path(__file__).resolve().parents[1]
    docker = (root / "services" / "Dockerfile").read_text()
    spec = SpecifierSet(tomllib.loads((root / "pyproject.toml").read_text())["project"]["requires-python"])
    base = re.search(r"^ARG BASE=python:(\d+\.\d+)", docker, re.M)
    assert base and spec.contains(base.group(1) + ".0"), base
    assert "nvidia/cuda" not in docker  # CUDA comes from the wheels, not from a base with another Python
    for arg in re.findall(r"--build-arg (\w+)=", docker):
        assert re.search(rf"^ARG {arg}=", docker, re.M), f"documented build arg {arg} is not declared"


@pytest.mark.parametrize("name", ["dev", "production"])
def test_kubectl_kustomize_renders_what_the_python_renderer_checks(name):
    """Where kubectl is installed: its `kubectl kustomize` (no cluster needed) gives the same objects, images,
    commands and environment as the renderer the tests above check, so their checks hold for the real output."""
    import shutil
    import subprocess

    if shutil.which("kubectl") is None:
        pytest.skip("kubectl is not installed")
    out = subprocess.run(["kubectl", "kustomize", str(DEPLOY / "overlays" / name)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    real = [d for d in yaml.safe_load_all(out.stdout) if d]
    ours = build(DEPLOY / "overlays" / name)
    assert sorted((o["kind"], o["metadata"]["name"]) for o in real) == sorted((o["kind"], o["metadata"]["name"]) for o in ours)

    def containers(objs):
        return {(d["metadata"]["name"], c["name"]): (c["image"], c.get("command"), sorted(e["name"] for e in c.get("env", [])))
                for d in by(objs, "Deployment").values() for c in d["spec"]["template"]["spec"]["containers"]}

    assert containers(real) == containers(ours)
    for d in by(real, "Deployment").values():
        if d["metadata"]["name"] != "redis":
            assert d["spec"]["template"]["spec"]["containers"][0]["command"][0] == "egoavatar-service"
