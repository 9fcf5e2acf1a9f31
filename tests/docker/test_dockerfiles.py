"""The images, without a Docker engine (docs/design.md §8): hadolint on both Dockerfiles, the CPU image's
entrypoint run as written with the image's environment, and the compose/Kubernetes files' shape.

A small reader below takes the Dockerfile apart (continuations joined, ENV as a dict, exec-form
ENTRYPOINT/CMD/HEALTHCHECK as argument lists): enough for docker/Dockerfile*, not a general parser.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from cape_client import image_b64

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
VENV_BIN = Path(sys.executable).parent  # where `cape`, `python` and `hadolint` live in this checkout
HADOLINT = shutil.which("hadolint", path=str(VENV_BIN)) or shutil.which("hadolint") or "hadolint"
DOCKERFILES = ["Dockerfile", "Dockerfile.cuda"]
_VAR = re.compile(r"\$(?:\{(\w+)\}|(\w+))")


# --- the reader -----------------------------------------------------------------------------------------


def instructions(path: Path) -> list[tuple[str, str]]:
    """(KEYWORD, arguments) in order; comments dropped, backslash continuations joined."""
    out, current = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if line.startswith("#") or (not current and not line):
            continue
        if line.endswith("\\"):
            current += line[:-1] + " "
            continue
        key, _, args = (current + line).strip().partition(" ")
        out.append((key.upper(), args.strip()))
        current = ""
    return out


def last(path: Path, keyword: str) -> str:
    found = [args for key, args in instructions(path) if key == keyword]
    assert found, f"{path.name} has no {keyword}"
    return found[-1]


def image_env(path: Path) -> dict[str, str]:
    """Every ENV of the Dockerfile, $VARs expanded as docker does (earlier ENVs, else the base image's)."""
    env: dict[str, str] = {}
    for key, args in instructions(path):
        if key == "ENV":
            words = shlex.split(args)
            if "=" not in words[0]:  # legacy `ENV KEY value`
                words = [f"{words[0]}={' '.join(words[1:])}"]
            for word in words:
                name, _, value = word.partition("=")
                env[name] = _VAR.sub(lambda m: env.get(m[1] or m[2], os.environ.get(m[1] or m[2], "")), value)
    return env


def exec_form(path: Path, keyword: str) -> list[str]:
    args = last(path, keyword)
    assert args.startswith("["), f"{keyword} must use the exec form (signals reach the server): {args}"
    return json.loads(args)


def healthcheck(path: Path) -> tuple[dict[str, str], list[str]]:
    opts, _, cmd = last(path, "HEALTHCHECK").partition("CMD")
    return dict(o.lstrip("-").split("=", 1) for o in opts.split()), json.loads(cmd.strip())


# --- lint and static checks ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", DOCKERFILES)
def test_hadolint(name: str) -> None:
    """Not skipped when hadolint is missing: it is part of the dev extra (`pip install -e .[dev]`)."""
    result = subprocess.run([HADOLINT, str(DOCKER / name)], capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.parametrize("name", DOCKERFILES)
def test_image_contract(name: str) -> None:
    """Non-root, settings by environment, healthcheck with a start period, /models mountable, sources exist."""
    path = DOCKER / name
    env = image_env(path)
    assert env["CAPE_HOST"] == "0.0.0.0" and env["CAPE_PORT"] == last(path, "EXPOSE")
    assert last(path, "USER") not in ("root", "0")
    options, _ = healthcheck(path)
    assert "start-period" in options and "/healthz" in last(path, "HEALTHCHECK")
    assert "/models" in last(path, "VOLUME")
    assert exec_form(path, "ENTRYPOINT") == ["cape", "serve"]
    for key, args in instructions(path):
        if key == "COPY":  # the build context is the repository root
            for src in shlex.split(args)[:-1]:
                assert (ROOT / src).exists(), f"{name}: COPY {src} is not in the repository"


def test_cpu_image_installs_cpu_torch() -> None:
    path = DOCKER / "Dockerfile"
    text = " ".join(args for key, args in instructions(path) if key in ("ARG", "RUN"))
    assert "download.pytorch.org/whl/cpu" in text and "torch==2.13.0" in text


# --- the entrypoint, run as written ----------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def container_env(tiny_checkpoint: Path, tmp_path: Path) -> dict[str, str]:
    """The image's environment and nothing of ours, except:
    - CAPE_PORT: a free port (the image's 8000 may be taken on a shared machine);
    - CAPE_CHECKPOINT: the tiny checkpoint. The image serves the bundled models (cape/assets),
      a trained release artifact that a fresh tree may not hold yet and that takes longer to warm up;
    - PATH: this checkout's virtualenv first, standing in for the image's /usr/local/bin;
    - HOME and OMP_NUM_THREADS=1 (the CPU is shared with a training job)."""
    env = image_env(DOCKER / "Dockerfile")
    env.update(CAPE_PORT=str(free_port()), CAPE_CHECKPOINT=str(tiny_checkpoint), HOME=str(tmp_path),
               PATH=f"{VENV_BIN}:{env.get('PATH', '/usr/local/bin:/usr/bin:/bin')}", OMP_NUM_THREADS="1")
    return env


@pytest.mark.integration
def test_entrypoint_serves_plan(container_env: dict[str, str], tmp_path: Path) -> None:
    command = exec_form(DOCKER / "Dockerfile", "ENTRYPOINT") + _cmd(DOCKER / "Dockerfile")
    url = f"http://127.0.0.1:{container_env['CAPE_PORT']}"
    proc = subprocess.Popen(command, env=container_env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        _wait_ready(url, proc)
        frame = np.zeros((32, 32, 3), np.uint8)
        goal = frame.copy()
        goal[4:12, 20:28] = 200
        body = {"image": image_b64(frame), "goal": image_b64(goal), "horizon": 2, "steps": 1, "seed": 0}
        answer = httpx.post(f"{url}/v1/plan", json=body, timeout=60)
        assert answer.status_code == 200, answer.text
        assert np.asarray(answer.json()["actions"]).shape == (1, 2)
        _, check = healthcheck(DOCKER / "Dockerfile")  # the HEALTHCHECK command, as written, in that env
        assert subprocess.run(check, env=container_env, timeout=30, check=False).returncode == 0
    finally:
        proc.send_signal(signal.SIGTERM)  # what `docker stop` sends: the server must exit cleanly
        out, _ = proc.communicate(timeout=30)
    # uvicorn shuts down gracefully, then re-raises the signal, so the status says "terminated by SIGTERM".
    assert proc.returncode in (0, -signal.SIGTERM), out[-3000:]
    assert "Application shutdown complete" in out


def _cmd(path: Path) -> list[str]:
    return exec_form(path, "CMD") if any(k == "CMD" for k, _ in instructions(path)) else []


def _wait_ready(url: str, proc: subprocess.Popen, timeout: float = 90) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, f"the entrypoint exited: {proc.stdout.read()[-3000:] if proc.stdout else ''}"
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError("the server never became ready")


# --- compose and Kubernetes --------------------------------------------------------------------------------

try:
    import yaml
except ImportError:  # PyYAML comes with the dev environment; without it only these checks are skipped
    yaml = None
needs_yaml = pytest.mark.skipif(yaml is None, reason="PyYAML is needed to parse the compose and Kubernetes files")


@needs_yaml
def test_compose_has_the_server_and_its_healthcheck() -> None:
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    cape = compose["services"]["cape"]
    assert (DOCKER / cape["build"]["context"] / cape["build"]["dockerfile"]).is_file()
    check = cape["healthcheck"]
    assert "/healthz" in " ".join(check["test"]) and check["start_period"]
    assert "8000:8000" in cape["ports"]
    text = (DOCKER / "compose.yaml").read_text()  # the files its comments point to exist
    for ref in re.findall(r"(?:docker|docs)/[\w.-]+\.(?:yaml|md)", text):
        assert (ROOT / ref).is_file(), ref


@needs_yaml
def test_compose_replicas_behind_a_load_balancer() -> None:
    compose = yaml.safe_load((DOCKER / "compose.replicas.yaml").read_text())
    cape, lb = compose["services"]["cape"], compose["services"]["lb"]
    assert cape["deploy"]["replicas"] >= 2
    assert "ports" not in cape  # replicas share no host port: only the balancer is published
    assert "/readyz" in " ".join(cape["healthcheck"]["test"])  # the balancer waits for replicas that can plan
    assert lb["depends_on"]["cape"]["condition"] == "service_healthy"
    conf = compose["configs"][lb["configs"][0]["source"]]["content"]
    assert "server cape:8000" in conf and "proxy_next_upstream" in conf


@needs_yaml
def test_kubernetes_deployment_and_service() -> None:
    docs = {d["kind"]: d for d in yaml.safe_load_all((DOCKER / "k8s.yaml").read_text()) if d}
    deploy, service = docs["Deployment"], docs["Service"]
    pod = deploy["spec"]["template"]
    (container,) = pod["spec"]["containers"]
    port = container["ports"][0]["containerPort"]
    assert container["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": port}
    assert container["livenessProbe"]["httpGet"] == {"path": "/healthz", "port": port}
    assert {"requests", "limits"} <= container["resources"].keys()
    env = {e["name"]: e.get("value") for e in container["env"]}
    assert env["CAPE_PORT"] == str(port)
    assert deploy["spec"]["replicas"] >= 2
    assert deploy["spec"]["selector"]["matchLabels"].items() <= pod["metadata"]["labels"].items()
    assert service["spec"]["selector"].items() <= pod["metadata"]["labels"].items()
    assert service["spec"]["ports"][0]["targetPort"] in (port, container["ports"][0].get("name"))
