"""The curl one-liner of README.md and docs/service.md, run verbatim against a live server (only CAPE_URL set)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
DOCS = ("README.md", "docs/service.md")


def documented_curl(doc: str) -> str:
    """The bash block between the curl-plan markers of `doc`."""
    text = (ROOT / doc).read_text()
    section = re.search(r"<!-- curl-plan:start -->(.*?)<!-- curl-plan:end -->", text, re.S)
    assert section, f"{doc} lost its curl-plan markers"
    block = re.search(r"```bash\n(.*?)```", section.group(1), re.S)
    assert block, "no bash block between the curl-plan markers"
    return block.group(1)


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed on this machine")
@pytest.mark.parametrize("doc", DOCS)
def test_documented_curl_plans_from_two_image_files(server, doc):
    command = documented_curl(doc)  # run from the repository root on the shipped frames, as a user would
    assert command.lstrip().startswith("curl ") and "@clients/examples/frame.png" in command
    env = {**os.environ, "CAPE_URL": server.url}
    done = subprocess.run(["bash", "-c", command], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=120, check=False)
    assert done.returncode == 0, done.stderr + done.stdout
    body = json.loads(done.stdout)
    assert len(body["actions"]) >= 1 and all(len(a) == 2 for a in body["actions"])
    assert len(body["costs"]) == server.app.state.settings.default_iterations
