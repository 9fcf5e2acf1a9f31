"""`cape serve` as a user runs it (a subprocess), and the settings it builds from env and flags."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from cape.cli import build_parser
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
CAPE = [sys.executable, "-c", "import sys; from cape.cli import main; sys.exit(main())"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.integration
def test_cape_serve_runs_a_server_with_json_access_logs(tiny_checkpoint, tmp_path):
    port = _free_port()
    env = {**os.environ, "CAPE_THREADS": "1", "CAPE_PORT": "1", "CAPE_API_KEYS": ""}  # the flag beats CAPE_PORT
    log = (tmp_path / "stderr.log").open("w")
    proc = subprocess.Popen([*CAPE, "serve", "--host", "127.0.0.1", "--port", str(port), "--checkpoint",
                             str(tiny_checkpoint)], cwd=ROOT, env=env, stdout=log, stderr=log)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None, (tmp_path / "stderr.log").read_text()
            assert time.monotonic() < deadline, "cape serve never became ready"
            try:
                if httpx.get(f"{url}/readyz").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        r = httpx.get(f"{url}/v1/info", headers={"X-Request-ID": "cli-test-1"})
        assert r.status_code == 200 and r.json()["horizon"] == 4
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        log.close()
    lines = [json.loads(x) for x in (tmp_path / "stderr.log").read_text().splitlines() if x.startswith("{")]
    access = [x for x in lines if x.get("event") == "access" and x.get("request_id") == "cli-test-1"]
    assert access and access[0]["status"] == 200 and access[0]["path"] == "/v1/info"
    assert any(x.get("message") == "model ready" for x in lines)


def test_cape_serve_missing_checkpoint_fails_fast(tmp_path, capsys):
    from cape.cli import main

    assert main(["serve", "--checkpoint", str(tmp_path / "missing.safetensors")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_settings_from_environment(monkeypatch):
    monkeypatch.setenv("CAPE_API_KEYS", " alpha, beta ,,")
    monkeypatch.setenv("CAPE_MAX_BATCH", "4")
    monkeypatch.setenv("CAPE_DTYPE", "bf16")
    s = Settings()
    assert s.api_keys == ["alpha", "beta"] and s.max_batch == 4 and s.dtype == "bf16"
    assert "alpha" not in repr(s)  # keys stay out of logs
    monkeypatch.setenv("CAPE_API_KEYS", "")
    assert Settings().api_keys == []
    assert Settings(port=9).port == 9  # init arguments (the CLI flags) win over the environment


def test_serve_flags_parse():
    args = build_parser().parse_args(["serve", "--host", "0.0.0.0", "--port", "8123", "--checkpoint", "m.st"])
    assert (args.host, args.port, args.checkpoint) == ("0.0.0.0", 8123, "m.st")
