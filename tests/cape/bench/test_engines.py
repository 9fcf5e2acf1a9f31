"""`cape bench engines` on the tiny preset: the table's rows and the engines' latents against eager's.

Speed is not tested. The engine runs are skipped where the `engines` extra is not installed; the two
checks that need no engine (the exported module equals `predict_final`, and eager through the bench's
cost function plans exactly as `plan` does) always run.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cape import extras
from cape.bench.engine_backends import FinalStep
from cape.bench.engines import engine_costs
from cape.bench.predict import bench_model, random_context
from cape.cli import main
from cape.plan.cem import CEMConfig, goal_tokens, plan

TINY = ["bench", "engines", "--preset", "tiny", "--horizon", "3", "--samples", "24", "--elites", "4",
        "--iterations", "2", "--repeats", "1", "--threads", "1"]


@torch.no_grad()
def test_final_step_module_equals_predict_final() -> None:
    model = bench_model("tiny", "cpu")
    ctx = random_context(model, 1, 0)
    cand = torch.randn(1, 7, 3, model.config.action_dim, generator=torch.Generator().manual_seed(1))
    kv = [t for pair in ctx.kv or () for t in pair]
    assert torch.equal(FinalStep(model)(cand, kv), model.predict_final(ctx, cand))


def test_eager_cost_function_plans_bit_for_bit_as_plan() -> None:
    """The bench's cost function is `candidate_costs` around a forward: eager through it changes nothing."""
    model = bench_model("tiny", "cpu")
    ctx, cfg = random_context(model, 1, 0), CEMConfig(horizon=3, samples=24, elites=4, iterations=3)
    goal = goal_tokens(model, random_context(model, 1, 1), cfg.space)
    costs = engine_costs(lambda cand: model.predict_final(ctx, cand), model, goal, cfg.space)
    _, ours = plan(model, ctx, goal, cfg, seeds=[5], cost_fn=costs)
    _, theirs = plan(model, ctx, goal, cfg, seeds=[5])
    assert torch.equal(ours.plan, theirs.plan) and torch.equal(ours.costs, theirs.costs)


def test_missing_engines_exit_2_with_a_one_line_hint(monkeypatch, capsys) -> None:
    """Whichever of the extra's modules is missing first is named (CI has none of them, a dev box may have all)."""
    real = extras._importable
    missing = ("openvino", "onnxruntime")
    monkeypatch.setattr(extras, "_importable", lambda module: module not in missing and real(module))
    assert main(TINY) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "`engines` extra" in err[0] and "'openvino' is not installed" in err[0]


def run_tiny(tmp_path: Path, capsys, *argv: str) -> tuple[str, list[dict]]:
    pytest.importorskip("openvino")
    pytest.importorskip("onnxruntime")
    out = tmp_path / "engines.json"
    assert main([*TINY, *argv, "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["environment"]["packages"]["openvino"] and "cpu_model" in data["environment"]
    return capsys.readouterr().out, data["rows"]


def assert_close_to_eager(row: dict) -> None:
    assert row["status"] == "ok", row.get("error")
    assert row["fwd_ms"] > 0 and row["plan_ms"] > 0 and row["fwd_ratio"] > 0
    assert row["z_max_abs"] < 1e-4 and row["same_elites"], row  # fp32: rounding only
    assert row["plan_max_abs"] < 1e-3 and row["cost_max_abs"] < 1e-4, row


def test_bench_engines_rows_and_latents(tmp_path: Path, capsys) -> None:
    printed, rows = run_tiny(tmp_path, capsys, "--engines", "openvino", "onnxruntime-legacy")
    assert "fwd x eager" in printed and "z |d|" in printed
    assert [(r["engine"], r["dtype"]) for r in rows] == [
        (e, d) for d in ("fp32", "bf16") for e in ("eager", "openvino", "onnxruntime-legacy")]
    by = {(r["engine"], r["dtype"]): r for r in rows}
    assert by["eager", "fp32"]["z_max_abs"] == 0 and by["eager", "fp32"]["plan_equal"]
    for engine in ("openvino", "onnxruntime-legacy"):
        assert_close_to_eager(by[engine, "fp32"])
    # OpenVINO with a bf16 precision hint: within a few times eager bf16's own distance from fp32
    eager_bf16, ov_bf16 = by["eager", "bf16"], by["openvino", "bf16"]
    assert ov_bf16["status"] == "ok", ov_bf16.get("error")
    assert 0 < ov_bf16["z_max_abs_fp32"] < 4 * eager_bf16["z_max_abs_fp32"]
    # an engine that cannot run bf16 (ORT's CPU kernels, today) is a row with its error, not a crash
    ort_bf16 = by["onnxruntime-legacy", "bf16"]
    assert ort_bf16["status"] == "ok" or ort_bf16["error"]


@pytest.mark.slow
def test_bench_engines_compiling_engines(tmp_path: Path, capsys) -> None:
    """torch.compile(backend="openvino") and the dynamo ONNX exporter: each takes tens of seconds to build."""
    _, rows = run_tiny(tmp_path, capsys, "--dtypes", "fp32", "--engines", "openvino-compile", "onnxruntime")
    assert [r["engine"] for r in rows] == ["eager", "openvino-compile", "onnxruntime"]
    for row in rows[1:]:
        assert_close_to_eager(row)
