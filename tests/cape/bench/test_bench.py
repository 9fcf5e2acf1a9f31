"""`cape bench predict | plan` end to end on the tiny preset with minimal repeats (speed is not tested)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch._dynamo.utils
import torch.nn.functional as F

from cape import dtype as dtype_module
from cape import fused
from cape.bench import plan as bench_plan
from cape.bench.plan import PlanBench, count_flops, iteration_flops, problems
from cape.bench.predict import bench_model
from cape.cli import build_parser, main
from cape.plan.cem import CEMConfig


@pytest.fixture(autouse=True)
def small_square_floor(monkeypatch: pytest.MonkeyPatch) -> None:
    """The square products the floors are timed on, 2048 and 4096 wide, take seconds each in fp32 on two cores;
    these tests check what the rows hold, not the rate."""
    monkeypatch.setattr(bench_plan, "SQUARE_SIZES", (64, 128))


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
        assert row["gflops_square"] > 0 and row["x_square_floor"] > 0 and row["x_square_floor_paired"] > 0
        assert row["square_side"] in bench_plan.SQUARE_SIZES
        assert row["x_paper_gpu"] is None  # only the paper preset at the paper's N 300, J 15 is set against it
    assert data["paper_rtx4090_ms"]["ms_by_horizon"] == {"1": 335.0, "3": 340.0, "5": 356.0}


def test_bench_plan_compiled_records_the_compile(tmp_path: Path, capsys, inductor_cache: Path) -> None:
    out = tmp_path / "c.json"
    argv = ["bench", "plan", "--preset", "tiny", "--horizons", "3", "--dtypes", "fp32", "--samples", "16",
            "--elites", "2", "--iterations", "2", "--repeats", "1", "--naive-repeats", "1", "--lockstep-preset",
            "tiny", "--lockstep-batch", "2", "--lockstep-horizons", "3", "--compile", "--json", str(out)]
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    assert main(argv) == 0
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] > graphs  # compiled, not run eagerly
    row, = json.loads(out.read_text())["plan"]
    assert row["compile_s"] > 0 and row["cached_ms"] > 0 and row["gflop_per_plan"] > 0  # FLOPs counted eagerly
    assert json.loads(out.read_text())["options"]["compile"] is True


def test_the_paired_floor_is_the_median_of_each_rounds_ratio(monkeypatch: pytest.MonkeyPatch) -> None:
    # 1 GFLOP a plan; rounds of 100, 200, 300 ms beside square rates of 40, 10, 10 GFLOP/s: floors of 25, 100 and
    # 100 ms, ratios of 4, 2 and 3. The medians' ratio would be 200 ms over 100 ms, 2.
    monkeypatch.setattr(bench_plan, "fastest_square", lambda *args: (2048, 12.0))
    monkeypatch.setattr(bench_plan, "paired_plan_ms", lambda *args: ([100.0, 200.0, 300.0], [40.0, 10.0, 10.0]))
    timing = bench_plan.cached_timing(PlanBench(repeats=3), bench_model("tiny", "cpu"), lambda: None, 10**9)
    assert timing == {"cached_ms": 200.0, "gflops_square": 12.0, "square_side": 2048, "x_square_floor_paired": 3.0}


def test_paired_rounds_time_one_plan_then_one_product() -> None:
    calls: list[str] = []
    plans, rates = bench_plan.paired_plan_ms(lambda: calls.append("plan"), 64, torch.float32,
                                             torch.device("cpu"), repeats=3)
    assert calls == ["plan"] * 4  # one warm-up, then one a round
    assert len(plans) == len(rates) == 3 and all(r > 0 for r in rates)


def test_paper_ratio_only_for_the_papers_plan() -> None:
    opts = PlanBench(samples=300, iterations=15)
    assert bench_plan.paper_ratio(opts, "paper", 5, 178.0) == 0.5
    assert bench_plan.paper_ratio(opts, "demo", 5, 178.0) is None
    assert bench_plan.paper_ratio(opts, "paper", 2, 178.0) is None
    assert bench_plan.paper_ratio(PlanBench(samples=100, iterations=15), "paper", 5, 178.0) is None


def test_flop_count_includes_cpu_attention() -> None:
    q, k = torch.randn(1, 2, 6, 8), torch.randn(1, 2, 5, 8)
    assert count_flops(lambda: F.scaled_dot_product_attention(q, k, k)) == 4 * 2 * 6 * 5 * 8


def test_iteration_flops_scale_with_samples() -> None:
    model = bench_model("tiny", "cpu")
    ctx, goal = problems(model, 1, 0, "projected")
    f10 = iteration_flops(model, ctx, goal, CEMConfig(horizon=3, samples=10, elites=2, space="projected"))
    f20 = iteration_flops(model, ctx, goal, CEMConfig(horizon=3, samples=20, elites=2, space="projected"))
    assert f20 == pytest.approx(2 * f10, rel=1e-6) and f10 > 0


def _exited(pid: int) -> bool:
    """Gone, or a zombie waiting for its new parent to reap it (it no longer runs)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return True
    return state in ("Z", "X")


def test_bench_plan_with_a_neighbour_records_it_and_kills_it(tmp_path: Path, monkeypatch, capsys) -> None:
    started: list[subprocess.Popen] = []
    alive_while_measuring: list[bool] = []

    class Recording(subprocess.Popen):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            if bench_plan._SPINNER in args[0]:  # not the subprocesses libraries run (ldconfig -p ...)
                started.append(self)

    def measure(opts):
        alive_while_measuring.extend(p.poll() is None for p in started)
        return real_measure(opts)

    real_measure = bench_plan._measure
    monkeypatch.setattr(bench_plan.subprocess, "Popen", Recording)
    monkeypatch.setattr(bench_plan, "_measure", measure)
    out = tmp_path / "n.json"
    argv = ["bench", "plan", "--preset", "tiny", "--horizons", "1", "--dtypes", "fp32", "--samples", "8",
            "--elites", "2", "--iterations", "1", "--repeats", "1", "--naive-repeats", "1", "--lockstep-preset",
            "tiny", "--lockstep-batch", "2", "--lockstep-horizons", "1", "--neighbours", "1", "--threads", "1",
            "--json", str(out)]
    threads = torch.get_num_threads()
    try:  # one thread: two beside a spinning neighbour on this 2-core machine are ~40x slower
        assert main(argv) == 0
    finally:
        torch.set_num_threads(threads)
    assert len(started) == 1 and alive_while_measuring == [True]
    assert started[0].returncode is not None  # killed and reaped before the table was printed
    data = json.loads(out.read_text())
    assert [r["neighbours"] for r in data["plan"] + data["lockstep"]] == [1, 1]
    assert all(r["threads"] == "1" for r in data["plan"] + data["lockstep"])
    env = data["environment"]
    assert set(env["cpu_flags"] or {}) >= {"amx_bf16", "amx_tile", "avx512_bf16", "avx512f", "avx2"} \
        or env.get("cpu_info_error")
    assert env["threads"] == 1
    assert env["fused_bf16_mlp"] is fused.available()  # says whether bf16 rows ran cape.fused's kernel
    assert "neighbours" in capsys.readouterr().out


def test_neighbours_are_killed_on_ctrl_c() -> None:
    with pytest.raises(KeyboardInterrupt), bench_plan.neighbours(2) as procs:
        assert all(p.poll() is None for p in procs)  # spinning: each said so before the block began
        raise KeyboardInterrupt
    assert len(procs) == 2 and all(p.returncode == -signal.SIGKILL for p in procs)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_an_orphaned_neighbour_stops_by_itself() -> None:
    """If the benchmark dies without its finally (SIGKILL), the spinner notices its parent is gone."""
    parent = ("import os, subprocess, sys\n"
              f"p = subprocess.Popen([sys.executable, '-c', {bench_plan._SPINNER!r}], stdout=subprocess.PIPE)\n"
              "p.stdout.readline()\n"
              "print(p.pid, flush=True)\n"
              "os._exit(0)\n")
    pid = int(subprocess.run([sys.executable, "-c", parent], capture_output=True, text=True, check=True).stdout)
    deadline = time.monotonic() + 10
    while not _exited(pid):
        assert time.monotonic() < deadline, f"spinner {pid} outlived its parent"
        time.sleep(0.05)


def test_cpu_environment_when_cpuinfo_is_unreadable(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(dtype_module, "CPUINFO", tmp_path / "missing")
    env = bench_plan.cpu_environment()
    assert env["cpu_model"] is None and env["cpu_flags"] is None and "cannot read" in env["cpu_info_error"]


def test_negative_neighbours_are_refused() -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "plan", "--neighbours", "-1"])


@pytest.mark.skipif(not fused.available(), reason="this CPU/build has no oneDNN bf16 linear")
def test_the_fused_bf16_mlp_counts_the_flops_eager_would(monkeypatch: pytest.MonkeyPatch) -> None:
    model = bench_model("tiny", "cpu").cast(torch.bfloat16)
    ctx, goal = problems(model, 1, 0, "projected")
    cfg = CEMConfig(horizon=3, samples=8, elites=2, space="projected")
    fused_flops = iteration_flops(model, ctx, goal, cfg)
    monkeypatch.setattr(fused, "FUSED_DTYPES", ())
    assert fused_flops == iteration_flops(model, ctx, goal, cfg) > 0
