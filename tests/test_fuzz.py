"""Issue #26: schemathesis against the gateway's own /openapi.json (every phase, 30 examples per operation, with a
valid token and without one) over real HTTP, with pass-through stage workers: no server error, no response that
its schema does not document (status, content type, headers, body)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from gateway_harness import local_gateway

pytest.importorskip("schemathesis", reason="the dev extra (make setup) installs schemathesis")
pytestmark = pytest.mark.slow
CHECKS = "not_a_server_error,status_code_conformance,content_type_conformance,response_headers_conformance," \
         "response_schema_conformance"
TOKENS = {"tenantA": "tokA-fuzz-00000001", "tenantB": "tokB-fuzz-00000002"}


@pytest.fixture(scope="module")
def gateway(tmp_path_factory):
    # the fuzzer sends many requests without a valid token from one address on purpose
    with local_gateway(tmp_path_factory.mktemp("jobs"), tokens=TOKENS, max_upload_mb=2, rate_per_s=1000,
                       rate_burst=10_000, auth_fail_burst=100_000) as g:
        yield g


def schemathesis_run(url: str, report: Path, headers: list[str]) -> dict:
    st = shutil.which("st", path=str(Path(sys.executable).parent)) or "st"
    cmd = [st, "run", f"{url}/openapi.json", "--phases", "examples,coverage,fuzzing,stateful", "--max-examples", "30",
           "--checks", CHECKS, "--seed", "26", "--workers", "1", "--request-timeout", "30", "--no-color",
           "--generation-database", "none", "--report", "json", "--report-json-path", str(report),
           "--continue-on-failure"]
    for h in headers:
        cmd += ["-H", h]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=report.parent)  # its .schemathesis/ there
    assert report.is_file(), proc.stdout[-4000:] + proc.stderr[-2000:]
    return {"rc": proc.returncode, "out": proc.stdout, "report": json.loads(report.read_text())}


@pytest.mark.parametrize("token", ["valid", "none"])
def test_schemathesis_finds_no_server_error_and_no_schema_violation(gateway, tmp_path, token):
    headers = [f"Authorization: Bearer {TOKENS['tenantA']}"] if token == "valid" else []
    run = schemathesis_run(gateway.url, tmp_path / "report.json", headers)
    report = run["report"]
    assert run["rc"] == 0 and not report["failures"] and not report["errors"], run["out"][-6000:]
    assert report["operations"]["tested"] == report["operations"]["total"] >= 15
    assert {k: v["status"] for k, v in report["phases"].items() if k != "examples"} == \
        {"coverage": "success", "fuzzing": "success", "stateful": "success"}  # the schema has no examples to replay
    assert report["test_cases"]["generated"] >= 30 * report["operations"]["total"]
