"""`cape bench predict | plan` end to end on the tiny preset with minimal repeats (speed is not tested)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from cape.bench.plan import count_flops, iteration_flops, problems
from cape.bench.predict import bench_model
from cape.cli import main
from cape.plan.cem import CEMConfig


def test_bench_predict(tmp_path: Path, capsys) -> None:
    out = tmp_path / "p.json"
    assert main(["bench", "predict", "--preset", "tiny", "--samples", "8", "--repeats", "1",
                 "--json", str(out)]) == 0
    assert "plain/cached" in capsys.readouterr().out
    rows = json.loads(out.read_text())["rows"]
    assert [r["horizon"] for r in rows] == [1, 3]  # tiny's max horizon is 4
    assert all(r["cached_ms"] > 0 and r["ratio"] > 0 for r in rows)


def test_bench_plan(tmp_path: Path, capsys) -> None:
    out = tmp_path / "b.json"
    argv = ["bench", "plan", "--preset", "tiny", "--horizons", "1", "3", "--samples", "16", "--elites", "2",
            "--iterations", "2", "--repeats", "1", "--naive-repeats", "1", "--lockstep-preset", "tiny",
            "--lockstep-batch", "2", "--lockstep-horizons", "3", "--json", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "naive/cached" in printed and "throughput" in printed
    data = json.loads(out.read_text())
    assert len(data["plan"]) == 4 and len(data["lockstep"]) == 2  # 2 horizons x 2 dtypes; 1 x 2
    for row in data["plan"]:
        assert row["cached_ms"] > 0 and row["naive_ms"] > 0 and row["gflop_per_plan"] > 0
        assert row["gflops_matmul"] > 0 and row["x_floor"] > 0


def test_flop_count_includes_cpu_attention() -> None:
    q, k = torch.randn(1, 2, 6, 8), torch.randn(1, 2, 5, 8)
    assert count_flops(lambda: F.scaled_dot_product_attention(q, k, k)) == 4 * 2 * 6 * 5 * 8


def test_iteration_flops_scale_with_samples() -> None:
    model = bench_model("tiny", "cpu")
    ctx, goal = problems(model, 1, 0, "projected")
    f10 = iteration_flops(model, ctx, goal, CEMConfig(horizon=3, samples=10, elites=2))
    f20 = iteration_flops(model, ctx, goal, CEMConfig(horizon=3, samples=20, elites=2))
    assert f20 == pytest.approx(2 * f10, rel=1e-6) and f10 > 0
