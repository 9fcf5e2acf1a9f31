"""`cape bench serve` end to end with random tiny weights and minimal counts (two real servers)."""

from __future__ import annotations

import json

import pytest

from cape.cli import main

pytestmark = pytest.mark.integration


def test_bench_serve_prints_the_table(tmp_path, capsys):
    out = tmp_path / "bench.json"
    code = main(["bench", "serve", "--preset", "tiny", "--samples", "16", "--iterations", "2", "--elites", "4",
                 "--requests", "2", "--clients", "1,2", "--threads", "1", "--json", str(out)])
    assert code == 0
    table = capsys.readouterr().out
    assert "plans/s" in table and "HTTP overhead" in table
    report = json.loads(out.read_text())
    assert [(r["batching"], r["clients"]) for r in report["rows"]] == [("on", 1), ("on", 2), ("off", 1), ("off", 2)]
    assert all(r["p99_ms"] >= r["p50_ms"] > 0 and r["plans_per_s"] > 0 for r in report["rows"])
    assert {"on", "off", "in_process_ms"} == set(report["overhead"])
