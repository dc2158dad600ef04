"""The package as the image installs it (issue #20): a wheel built from the sources carries the generated gRPC
code, the assets and the web page, and runs a service from site-packages through its one entry point; every
import is a declared dependency; the serving path imports nothing from the ``[studio]`` extra."""

from __future__ import annotations

import ast
import fnmatch
import importlib.metadata as md
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import time
import tomllib
from pathlib import Path

import pytest
from redis_server import redis_server

from egoavatar.pipeline.healthcheck import check
from egoavatar.pipeline.topology import free_port

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
OURS = ("egoavatar", "services", "clients")
# what a running service imports: the services, the clients and the pipeline (with what they import)
SERVING_ROOTS = ("services", "clients", "egoavatar/pipeline")


def _dist(requirement: str) -> str:
    return re.split(r"[\s;\[<>=!~]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def _sources(*roots: str) -> list[Path]:
    files = []
    for r in roots:
        p = ROOT / r
        files += [p] if p.is_file() else sorted(p.rglob("*.py"))
    return [f for f in files if "_pb2" not in f.name and "__pycache__" not in f.parts]


def _imports(path: Path) -> list[str]:
    """Every absolute module name ``path`` imports, at the top or inside functions."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append(node.module)
            out += [f"{node.module}.{a.name}" for a in node.names]  # `from pkg import module`
    return out


def _module_file(name: str) -> Path | None:
    base = ROOT.joinpath(*name.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    return ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)


def serving_modules() -> list[str]:
    """Our modules reachable from SERVING_ROOTS through any import statement (lazy ones included)."""
    todo = [_module_name(f) for f in _sources(*SERVING_ROOTS)]
    seen: set[str] = set()
    while todo:
        name = todo.pop()
        f = _module_file(name)
        if name in seen or f is None:
            continue
        seen.add(name)
        todo += [m for m in _imports(f) if m.split(".")[0] in OURS]
    return sorted(seen)


def extra_modules(extra: str) -> set[str]:
    """The top-level modules the distributions of ``extra`` install (from their RECORD files)."""
    names = set()
    for req in PYPROJECT["project"]["optional-dependencies"][extra]:
        for f in md.distribution(_dist(req)).files or []:
            top = f.parts[0]
            if top in ("..", "__pycache__") or top.endswith((".dist-info", ".data", ".libs")):
                continue
            names.add(top.split(".")[0])
    return names - {"bin"}


def test_every_import_is_a_declared_dependency():
    declared = {_dist(r) for r in PYPROJECT["project"]["dependencies"]}
    extras = {_dist(r) for reqs in PYPROJECT["project"]["optional-dependencies"].values() for r in reqs}
    by_module = md.packages_distributions()
    undeclared = {}
    for f in _sources(*OURS):
        for name in _imports(f):
            top = name.split(".")[0]
            if top in OURS or top in sys.stdlib_module_names or top == "__future__":
                continue
            dists = {_dist(d) for d in by_module.get(top, [top])}
            if not dists & (declared | extras):
                undeclared.setdefault(top, set()).add(str(f.relative_to(ROOT)))
    assert not undeclared, f"imported but not declared in pyproject.toml: {undeclared}"


def test_the_serving_path_needs_nothing_from_the_studio_extra():
    """With the [studio] extra's modules made unimportable (as in the image), every module the services reach
    imports, and the pipeline runs the sample through all four stages, reading its head-pose track."""
    blocked = extra_modules("studio")
    assert {"embreex", "anny", "warp", "xatlas", "fast_simplification"} <= blocked
    mods = serving_modules()
    assert "egoavatar.pipeline.stages" in mods and "services.gateway.media" in mods
    third_party = {m.split(".")[0] for f in map(_module_file, mods) for m in _imports(f)}
    assert not third_party & blocked, f"the serving path imports {third_party & blocked}"
    script = textwrap.dedent("""
        import importlib, importlib.abc, sys
        blocked, mods = set(sys.argv[1].split(",")), sys.argv[2].split(",")

        class NotInstalled(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in blocked:
                    raise ModuleNotFoundError(f"No module named {name!r} (the [studio] extra)", name=name)

        sys.meta_path.insert(0, NotInstalled())
        for m in mods:
            importlib.import_module(m)
        from egoavatar.pipeline.stages import make_stage
        from egoavatar.pipeline.warmup import warm_stage
        from services.gateway.artifacts import Characters
        from services.gateway.context import Gateway
        from services.gateway.core.config import Settings
        from services.gateway.media import read_head_pose
        from egoavatar.paths import assets_dir

        warm_stage(make_stage("render", max_avatars=1), ["s1"], frames=1)  # pose, ik, geometry, render
        assert read_head_pose(assets_dir() / "samples/s1_test_hmd/head_pose.csv", 5).shape == (5, 4, 4)
        assert Characters().static_head_pose("s1").shape == (4, 4)
        gw = Gateway(Settings(environment="development"))
        gw._warm_up()
        assert gw.warm.is_set(), gw.warm_error
        leaked = sorted(m for m in sys.modules if m.split(".")[0] in blocked)
        assert not leaked, leaked
        print("serving path ok")
    """)
    r = subprocess.run([sys.executable, "-c", script, ",".join(sorted(blocked)), ",".join(mods)], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "serving path ok" in r.stdout, r.stderr[-3000:]


def _copy_sources(dest: Path) -> None:
    """The files a build context holds: tracked and not-ignored files (git), no generated code."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                            capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, listed):
        src = ROOT / rel
        if src.is_file() and rel.split("/")[0] in ("pyproject.toml", "setup.py", "README.md", *OURS, "protos", "assets"):
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    assert not list((dest / "egoavatar" / "v1").glob("*_pb2*"))


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A virtual environment with egoavatar installed from a wheel built from the sources (not editable);
    its dependencies come from this interpreter's site-packages, after the wheel on sys.path."""
    tmp = tmp_path_factory.mktemp("wheel")
    _copy_sources(tmp / "src")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(tmp / "dist"), str(tmp / "src")], check=True, capture_output=True, timeout=600)
    wheel = next((tmp / "dist").glob("egoavatar-*.whl"))
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "-q",
                    "--no-deps", str(wheel)], check=True, capture_output=True, timeout=300)
    site = next((venv / "lib").glob("python3*/site-packages"))
    (site / "zz_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return venv


def test_the_wheel_carries_generated_code_assets_and_the_web_page(installed):
    probe = textwrap.dedent("""
        import egoavatar, egoavatar.v1.egoavatar_pb2, egoavatar.v1.egoavatar_pb2_grpc, services.gateway.main
        from pathlib import Path
        from egoavatar.paths import assets_dir
        from services.gateway.main import STATIC
        print(Path(egoavatar.__file__).parent, assets_dir(), (STATIC / "index.html").is_file(),
              (assets_dir() / "avatars" / "s1" / "manifest.json").is_file())
    """)
    r = subprocess.run([str(installed / "bin" / "python"), "-c", probe], cwd=installed, capture_output=True, text=True,
                       env={k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "EGOAVATAR_ASSETS")})
    assert r.returncode == 0, r.stderr[-2000:]
    package, assets, page, manifest = r.stdout.split()
    assert package.startswith(str(installed)) and assets.startswith(str(installed)), r.stdout
    assert page == "True" and manifest == "True"
    for script in ("egoavatar-service", "egoavatar-rest", "egoavatar-headset", "egoavatar"):
        assert (installed / "bin" / script).is_file(), script
    r = subprocess.run([str(installed / "bin" / "egoavatar-rest"), "--help"], capture_output=True, text=True, cwd=installed)
    assert r.returncode == 0 and "--token" in r.stdout, r.stderr[-2000:]


def test_a_service_starts_from_site_packages_through_its_entry_point(installed, tmp_path):
    """`egoavatar-service pose` from the installed wheel, in a foreign directory: it imports the generated code,
    finds the avatar, the models and the sample for its warm-up, and says SERVING."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "EGOAVATAR_ASSETS")}
    with redis_server() as url:
        env |= {"EGOAVATAR_REDIS_URL": url, "EGOAVATAR_GRPC_PORT": str(port), "EGOAVATAR_WARMUP": "s1",
                "NUMBA_CACHE_DIR": str(tmp_path / "numba"), "OMP_WAIT_POLICY": "PASSIVE"}
        # the child appends (O_APPEND) and the test reads the file by name: a shared file offset would let the
        # test's reads rewind the child's writes over its own earlier lines
        path = tmp_path / "pose.log"
        log = path.open("ab")
        proc = subprocess.Popen([str(installed / "bin" / "egoavatar-service"), "pose"], cwd=tmp_path, env=env,
                                stdout=log, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 300
            while not check("127.0.0.1", port, timeout=1.0):
                assert proc.poll() is None and time.monotonic() < deadline, path.read_text()[-3000:]
                time.sleep(0.5)
            assert "stage pose warm in" in path.read_text()
        finally:
            proc.terminate()
            proc.wait(30)
            log.close()


def test_the_build_context_leaves_out_local_state():
    """.dockerignore keeps the checkout's history, environments, data and generated code out of the image build."""
    patterns = [p.strip() for p in (ROOT / ".dockerignore").read_text().splitlines() if p.strip() and not p.startswith("#")]

    def ignored(path: str) -> bool:
        parts = path.split("/")
        return any(fnmatch.fnmatch("/".join(parts[:i]), p.removeprefix("**/")) or fnmatch.fnmatch(parts[i - 1], p.removeprefix("**/"))
                   for p in patterns for i in range(1, len(parts) + 1))

    for local in (".git/HEAD", ".venv/bin/python", "data/s1_test_hmd/dataset.json", "runs/gp/checkpoint.pt",
                  "egoavatar/v1/egoavatar_pb2.py", "egoavatar/__pycache__/paths.cpython-311.pyc", "egoavatar.egg-info/PKG-INFO"):
        assert ignored(local), local
    docker = (ROOT / "services" / "Dockerfile").read_text()
    for src in re.findall(r"^COPY (?!--from)(.+) \S+$", docker, re.M):
        for path in src.split():
            assert (ROOT / path).exists() and not ignored(path.rstrip("/")), path
