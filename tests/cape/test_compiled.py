"""cape.compiled: the predictor through inductor for the shapes allowed, eager for every other call."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cape import CapeConfig, CapeModel
from cape.compiled import CACHE_ENV, cache_dir, compile_predictor
from cape.plan.cem import CEMConfig, plan

TINY = CapeConfig.preset("tiny")


def _problem(model: CapeModel) -> tuple:
    frames = torch.zeros(2, TINY.image_size, TINY.image_size, 3, dtype=torch.uint8)
    frames[1] += 80
    with torch.no_grad():
        return model.context(frames[:1]), model.project(model.encode_state(model.context(frames[1:])))


def test_allowed_shapes_compile_once_and_plan_as_eager(inductor_cache: Path) -> None:
    torch.manual_seed(0)
    model = CapeModel(TINY).eval()
    ctx, goal = _problem(model)
    cfg, other = (CEMConfig(horizon=3, samples=n, elites=4, iterations=3, space="projected") for n in (16, 8))
    with torch.inference_mode():
        eager, eager_info = plan(model, ctx, goal, cfg, seeds=[0])
        eager_other, _ = plan(model, ctx, goal, other, seeds=[0])
        step = compile_predictor(model)
        step.allow(batch=1, samples=16, horizon=3)
        actions, info = plan(model, ctx, goal, cfg, seeds=[0])
        first = dict(step.seconds)
        plan(model, ctx, goal, cfg, seeds=[0])
        unlisted, _ = plan(model, ctx, goal, other, seeds=[0])
    assert set(first) == {"decode_final 1x16x3", "decode_final 1x1x3"} and step.seconds == first
    assert torch.allclose(actions, eager, atol=1e-5) and torch.allclose(info.costs, eager_info.costs, atol=1e-5)
    assert torch.equal(unlisted, eager_other)  # a shape not allowed runs the eager method itself
    assert any(inductor_cache.iterdir())  # the graphs persist for the next start


def test_the_graphs_are_compiled_frozen(inductor_cache: Path) -> None:
    """Freezing is the lever that pays (docs/benchmarks.md, "Session 24"): the weights become constants of the
    graph, so a later write to them reaches the eager forward and not the compiled one."""
    torch.manual_seed(0)
    model = CapeModel(TINY).eval()
    ctx, _ = _problem(model)
    cand = torch.randn(1, 16, 3, TINY.action_dim)
    step = compile_predictor(model)
    step.allow(batch=1, samples=16, horizon=3)
    with torch.no_grad():
        before = model.predict_final(ctx, cand)
        model.dec_blocks[0].mlp.fc.weight.neg_()
        compiled, eager = model.predict_final(ctx, cand), type(model).decode_final(model, ctx, cand)
    step.remove()
    assert torch.equal(compiled, before)  # the frozen copy
    assert not torch.allclose(eager, before, atol=1e-3)  # the write itself changed the forward


def test_what_is_not_allowed_never_reaches_the_compiled_graph() -> None:
    model = CapeModel(TINY).eval()
    ctx, _ = _problem(model)
    step = compile_predictor(model)
    step.allow(batch=1, samples=16, horizon=3)
    assert torch._dynamo.config.recompile_limit >= 10  # room for every allowed shape beside dynamo's own 8

    def never(*args: object) -> torch.Tensor:
        raise AssertionError("the compiled graph ran")

    step.forward.compiled = never
    step.forward.seconds[(1, 16, 3)] = 1.0  # as if compiled: the next call would use it
    grad = torch.zeros(1, 16, 3, TINY.action_dim, requires_grad=True)
    assert model.predict_final(ctx, grad).requires_grad  # a gradient: eager
    with torch.no_grad():
        model.predict_final(ctx, torch.zeros(1, 8, 3, TINY.action_dim))  # a shape not allowed
        model.predict_final(ctx.uncached(), torch.zeros(1, 16, 3, TINY.action_dim))  # no K/V: the naive path
        with pytest.raises(AssertionError, match="compiled graph ran"):
            model.predict_final(ctx, torch.zeros(1, 16, 3, TINY.action_dim))


def test_bad_use_is_refused_with_the_fix(inductor_cache: Path) -> None:
    with pytest.raises(ValueError, match=r"model\.eval"):
        compile_predictor(CapeModel(TINY))
    model = CapeModel(TINY).eval()
    with pytest.raises(ValueError, match="samples=0"):
        compile_predictor(model).allow(batch=1, samples=0, horizon=3)
    with pytest.raises(ValueError, match="compiled already"):
        compile_predictor(model).remove()  # the first call's wrapper stays; this one never exists
    vars(model).pop("decode_final")
    compile_predictor(model).remove()
    assert "decode_final" not in vars(model)  # back to the class's method


def test_cache_dir_outlives_a_reboot_unless_set(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv(CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache_dir() == tmp_path / "cape" / "inductor"
    monkeypatch.setenv(CACHE_ENV, "/somewhere")
    assert cache_dir() == Path("/somewhere")
