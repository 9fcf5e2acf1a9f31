"""CapeModel: shapes, batching, causality, the cached K/V path, validation, normalisation, DINOv2."""

from __future__ import annotations

import pytest
import torch

from cape import CapeConfig, CapeModel, Context
from cape.errors import CapeInputError

TINY = CapeConfig.preset("tiny")
DINO_TINY = CapeConfig(encoder="dinov2", image_size=28, encoder_dim=32, d_model=32, n_heads=2, n_ctx_layers=1,
                       n_dec_layers=1, horizon=3, action_dim=2, proj_hidden=16, proj_dim=8)


def _images(b: int, h: int = 16, w: int = 16, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, h, w, 3), dtype=torch.uint8, generator=g)


@pytest.fixture(scope="module")
def model() -> CapeModel:
    torch.manual_seed(0)
    return CapeModel(TINY).eval()


@pytest.fixture(scope="module")
def ctx(model) -> Context:
    with torch.no_grad():
        return model.context(_images(3))


# --- shapes --------------------------------------------------------------------------------------------


def test_context_shapes(model, ctx):
    B, T, d = 3, TINY.num_tokens, TINY.d_model
    assert ctx.tokens.shape == (B, T, d)
    assert ctx.batch == B
    assert ctx.kv is not None and len(ctx.kv) == TINY.n_dec_layers
    for k, v in ctx.kv:
        assert k.shape == v.shape == (B, TINY.n_heads, T, TINY.head_dim)


def test_predict_shapes(model, ctx):
    torch.manual_seed(1)
    A, d = TINY.action_dim, TINY.d_model
    with torch.no_grad():
        for H in range(1, TINY.horizon + 1):
            assert model.predict(ctx, torch.randn(3, H, A)).shape == (3, H, d)
            assert model.predict(ctx, torch.randn(3, 5, H, A)).shape == (3, 5, H, d)


def test_encode_state_shape(model, ctx):
    with torch.no_grad():
        assert model.encode_state(ctx).shape == (3, TINY.d_model)


def test_project_returns_unit_vectors(model, ctx):
    torch.manual_seed(2)
    with torch.no_grad():
        u = model.project(model.predict(ctx, torch.randn(3, 4, 2, 2)))
        s = model.project(model.encode_state(ctx))
    assert u.shape == (3, 4, 2, TINY.proj_dim)
    assert s.shape == (3, TINY.proj_dim)
    torch.testing.assert_close(u.norm(dim=-1), torch.ones(3, 4, 2), atol=1e-5, rtol=0)
    torch.testing.assert_close(s.norm(dim=-1), torch.ones(3), atol=1e-5, rtol=0)


def test_features_shape(model):
    with torch.no_grad():
        assert model.features(_images(2)).shape == (2, TINY.num_tokens, TINY.encoder_dim)


@pytest.mark.parametrize(("h", "w"), [(37, 51), (16, 16), (8, 5), (200, 120)])
def test_preprocess_any_frame_size(model, h, w):
    x = model.preprocess(_images(2, h, w))
    assert x.shape == (2, 3, TINY.image_size, TINY.image_size)
    assert x.dtype == torch.float32
    assert torch.isfinite(x).all()
    with torch.no_grad():
        assert model.context(_images(2, h, w)).tokens.shape == (2, TINY.num_tokens, TINY.d_model)


def test_preprocess_normalisation(model):
    white = torch.full((1, 16, 16, 3), 255, dtype=torch.uint8)
    x = model.preprocess(white)  # conv encoder: mean 0.5, std 0.5 -> 1.0
    torch.testing.assert_close(x, torch.ones_like(x))


# --- batching, causality, caching ----------------------------------------------------------------------


def test_candidate_batch_equals_loop(model, ctx):
    torch.manual_seed(3)
    acts = torch.randn(3, 6, TINY.horizon, TINY.action_dim)
    with torch.no_grad():
        batched = model.predict(ctx, acts)
        for n in range(acts.shape[1]):
            single = model.predict(ctx, acts[:, n])
            torch.testing.assert_close(batched[:, n], single, atol=1e-5, rtol=0)


def test_batch_rows_are_independent(model):
    torch.manual_seed(4)
    imgs = _images(3, seed=5)
    acts = torch.randn(3, 2, TINY.horizon, TINY.action_dim)
    with torch.no_grad():
        ctx = model.context(imgs)
        full = model.predict(ctx, acts)
        for b in range(3):
            row = model.predict(ctx.select(slice(b, b + 1)), acts[b : b + 1])
            torch.testing.assert_close(full[b : b + 1], row, atol=1e-5, rtol=0)


def test_causality(model, ctx):
    torch.manual_seed(5)
    H = TINY.horizon
    acts = torch.randn(3, 4, H, TINY.action_dim)
    with torch.no_grad():
        base = model.predict(ctx, acts)
        for h in range(H):  # change action index h (step h + 1) onwards
            changed = acts.clone()
            changed[:, :, h:] = torch.randn_like(changed[:, :, h:]) * 3
            out = model.predict(ctx, changed)
            # predictions for steps 1..h depend only on actions 1..h: unchanged
            torch.testing.assert_close(out[:, :, :h], base[:, :, :h], atol=1e-6, rtol=0)
            # the prediction at step h + 1 sees the changed action: it moves
            assert (out[:, :, h] - base[:, :, h]).abs().amax() > 1e-3


def test_prefix_horizon_matches_full(model, ctx):
    """Predicting a shorter sequence equals the prefix of the longer prediction (also causality)."""
    torch.manual_seed(6)
    acts = torch.randn(3, 2, TINY.horizon, TINY.action_dim)
    with torch.no_grad():
        full = model.predict(ctx, acts)
        for H in range(1, TINY.horizon):
            torch.testing.assert_close(model.predict(ctx, acts[:, :, :H]), full[:, :, :H], atol=1e-6, rtol=0)


def test_cached_kv_equals_uncached(model, ctx):
    torch.manual_seed(7)
    acts = torch.randn(3, 7, TINY.horizon, TINY.action_dim)
    plain = ctx.uncached()
    assert plain.kv is None
    with torch.no_grad():
        torch.testing.assert_close(model.predict(ctx, acts), model.predict(plain, acts), atol=1e-5, rtol=0)
        torch.testing.assert_close(model.predict(ctx, acts[:, 0]), model.predict(plain, acts[:, 0]),
                                   atol=1e-5, rtol=0)
        torch.testing.assert_close(model.encode_state(ctx), model.encode_state(plain), atol=1e-5, rtol=0)


def test_encode_state_differs_from_predictions(model, ctx):
    torch.manual_seed(8)
    acts = torch.randn(3, 8, TINY.horizon, TINY.action_dim)
    with torch.no_grad():
        state = model.encode_state(ctx)  # (B, d)
        pred = model.predict(ctx, acts)  # (B, N, H, d)
        zero = model.predict(ctx, torch.zeros(3, 1, TINY.action_dim))
    gap = (pred - state[:, None, None]).abs().amax(dim=-1)
    assert gap.min() > 1e-4
    assert (zero[:, 0] - state).abs().amax(dim=-1).min() > 1e-4


def test_gradients_reach_trainable_parts():
    torch.manual_seed(9)
    m = CapeModel(TINY)
    ctx = m.context(_images(2))
    loss = m.project(m.predict(ctx, torch.randn(2, 3, 2, 2))).sum() + m.project(m.encode_state(ctx)).sum()
    loss.backward()
    for name in ("action_proj.weight", "empty_query", "pos", "in_proj.weight", "head.0.weight"):
        grad = dict(m.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    assert m.encoder.pos.grad is not None  # the conv encoder is trainable


def test_paper_dynamics_parameters():
    m = CapeModel(CapeConfig.preset("paper"), pretrained=False)
    n = m.dynamics_parameters()
    assert abs(n - 21.3e6) / 21.3e6 < 0.03, n
    assert all(not p.requires_grad for p in m.encoder.parameters())


# --- input validation -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "images",
    [
        torch.rand(2, 16, 16, 3),  # float
        torch.zeros(2, 16, 16, 3, dtype=torch.int32),
        torch.zeros(2, 3, 16, 16, dtype=torch.uint8),  # channels first
        torch.zeros(16, 16, 3, dtype=torch.uint8),  # no batch
        torch.zeros(2, 16, 16, 4, dtype=torch.uint8),  # RGBA
        torch.zeros(0, 16, 16, 3, dtype=torch.uint8),  # empty batch
        torch.zeros(1, 0, 16, 3, dtype=torch.uint8),  # empty frame
    ],
)
def test_bad_images_raise(model, images):
    with pytest.raises(CapeInputError) as info:
        model.context(images)
    assert info.value.field == "images"


def test_non_tensor_images_raise(model):
    import numpy as np

    with pytest.raises(CapeInputError) as info:
        model.context(np.zeros((1, 16, 16, 3), dtype=np.uint8))
    assert info.value.field == "images"
    assert "torch.Tensor" in str(info.value)


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda: torch.zeros(3, 2, 3), "action dimension 3"),  # wrong action dim
        (lambda: torch.zeros(3, 2, 5, 2), "horizon 5"),  # above max horizon 4
        (lambda: torch.zeros(3, 0, 2), "horizon 0"),
        (lambda: torch.tensor([[[0.0, float("nan")]]]).expand(3, 1, 2), "NaN"),
        (lambda: torch.tensor([[[0.0, float("inf")]]]).expand(3, 1, 2), "Inf"),
        (lambda: torch.zeros(2, 2, 2), "batch 2"),  # context batch is 3
        (lambda: torch.zeros(3, 2, 2, dtype=torch.int64), "floating-point"),
        (lambda: torch.zeros(3, 2), "shape"),
        (lambda: torch.zeros(3, 1, 1, 2, 2), "shape"),
    ],
)
@pytest.mark.parametrize("entry", ["predict", "predict_final"])
def test_bad_actions_raise(model, ctx, make, needle, entry):
    with pytest.raises(CapeInputError) as info:
        getattr(model, entry)(ctx, make())
    assert info.value.field == "actions"
    assert needle in str(info.value)


def test_input_error_is_value_error():
    assert issubclass(CapeInputError, ValueError)


# --- action normalisation --------------------------------------------------------------------------------


def test_normalize_denormalize_round_trip():
    torch.manual_seed(10)
    m = CapeModel(TINY)
    m.set_action_stats(torch.tensor([3.0, -2.0]), torch.tensor([0.5, 4.0]))
    raw = torch.randn(4, 5, 3, 2) * 5 + 1
    norm = m.normalize_actions(raw)
    torch.testing.assert_close(norm, (raw - torch.tensor([3.0, -2.0])) / torch.tensor([0.5, 4.0]))
    torch.testing.assert_close(m.denormalize_actions(norm), raw, atol=1e-5, rtol=1e-6)
    torch.testing.assert_close(m.normalize_actions(m.denormalize_actions(norm)), norm, atol=1e-5, rtol=1e-6)


def test_default_stats_are_identity():
    m = CapeModel(TINY)
    x = torch.randn(2, 3, 2)
    assert torch.equal(m.normalize_actions(x), x)


def test_set_action_stats_constant_dimension_stays_finite():
    m = CapeModel(TINY)
    m.set_action_stats(torch.tensor([1.0, 2.0]), torch.tensor([0.0, 2.0]))
    assert m.action_std.tolist() == [1.0, 2.0]
    assert torch.isfinite(m.normalize_actions(torch.randn(4, 2))).all()


def test_set_action_stats_wrong_shape():
    m = CapeModel(TINY)
    with pytest.raises(CapeInputError) as info:
        m.set_action_stats(torch.zeros(3), torch.ones(3))
    assert info.value.field == "action_stats"


# --- DINOv2 path (random tiny backbone, no download) ------------------------------------------------------


@pytest.fixture(scope="module")
def dino_model() -> CapeModel:
    torch.manual_seed(11)
    return CapeModel(DINO_TINY, pretrained=False).eval()


def test_dinov2_tiny_context_tokens(dino_model):
    assert DINO_TINY.num_tokens == (28 // 14) ** 2 + 1 == 5
    imgs = _images(2, 37, 51)
    with torch.no_grad():
        feats = dino_model.features(imgs)
        ctx = dino_model.context(imgs)
        z = dino_model.predict(ctx, torch.randn(2, 4, 3, 2))
    assert feats.shape == (2, 5, 32)
    assert ctx.tokens.shape == (2, 5, 32)
    assert z.shape == (2, 4, 3, 32)


def test_dinov2_encoder_frozen(dino_model):
    params = list(dino_model.encoder.parameters())
    assert params and all(not p.requires_grad for p in params)
    assert dino_model.encoder.frozen
    dino_model.train()
    try:
        assert not dino_model.encoder.backbone.training  # frozen encoder never leaves eval mode
    finally:
        dino_model.eval()
    enc = {id(p) for p in params}
    dynamics = sum(p.numel() for p in dino_model.parameters() if id(p) not in enc)
    assert dino_model.dynamics_parameters() == dynamics


def test_dinov2_imagenet_normalisation(dino_model):
    x = dino_model.preprocess(torch.zeros(1, 28, 28, 3, dtype=torch.uint8))
    expected = -torch.tensor([0.485, 0.456, 0.406]) / torch.tensor([0.229, 0.224, 0.225])
    torch.testing.assert_close(x[0, :, 0, 0], expected)


@pytest.mark.parametrize("horizon", [1, 3, 4])
@pytest.mark.parametrize("cached", [True, False])
def test_predict_final_is_the_last_step_of_predict(model, ctx, horizon, cached):
    c = ctx if cached else ctx.uncached()
    acts = torch.randn(3, 7, horizon, 2, generator=torch.Generator().manual_seed(horizon))
    with torch.no_grad():
        final, full = model.predict_final(c, acts), model.predict(c, acts)
        single = model.predict_final(c, acts[:, 0])
    assert final.shape == (3, 7, TINY.d_model) and single.shape == (3, TINY.d_model)
    torch.testing.assert_close(final, full[:, :, -1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(single, full[:, 0, -1], atol=1e-5, rtol=1e-5)


def test_cast_to_bf16_keeps_action_stats_fp32_and_follows_fp32(model):
    import copy

    m = copy.deepcopy(model)
    m.set_action_stats(torch.tensor([3.0, -1.0]), torch.tensor([30.0, 5.0]))
    ref = copy.deepcopy(m)
    assert m.cast(torch.bfloat16) is m and m.dtype == torch.bfloat16
    assert m.action_mean.dtype == torch.float32 and "action_mean" in dict(m.named_buffers())
    raw = torch.tensor([[10.0, 2.0]])
    assert torch.equal(m.normalize_actions(raw), ref.normalize_actions(raw))  # full-precision statistics
    images, acts = _images(2), torch.randn(2, 5, 3, 2, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ctx, ref_ctx = m.context(images), ref.context(images)  # uint8 frames; fp32 actions cast inside
        z, want = m.predict_final(ctx, acts), ref.predict_final(ref_ctx, acts)
        u = m.project(m.encode_state(ctx))
    assert ctx.tokens.dtype == z.dtype == u.dtype == torch.bfloat16
    cos = torch.nn.functional.cosine_similarity(z.float(), want, dim=-1)
    assert cos.min() > 0.99  # the same function, in bf16


def test_cast_to_bf16_puts_the_dynamics_mlp_in_bf16_and_keeps_its_statistics_fp32():
    m = CapeModel(TINY.replace(state_features=("x", "y"), dynamics_frame="residual", dynamics_state=("x", "y")))
    m.cast(torch.bfloat16)
    assert m.dynamics_heads() == [m.dynamics] and CapeModel(TINY).dynamics_heads() == []
    assert {p.dtype for p in m.dynamics.net.parameters()} == {torch.bfloat16}
    assert {b.dtype for b in m.dynamics.buffers()} == {torch.float32}
    with torch.no_grad():
        states = m.dynamics.rollout(torch.randn(1, 2), torch.randn(1, 3, 4, 2))
    assert states.dtype == torch.float32 and states.shape == (1, 3, 4, 2)


def test_dinov2_model_cast_to_bf16(dino_model):
    import copy

    m = copy.deepcopy(dino_model).cast(torch.bfloat16)
    imgs = _images(2, 37, 51)
    with torch.no_grad():
        ctx, ref = m.context(imgs), dino_model.context(imgs)
        z = m.predict_final(ctx, torch.randn(2, 4, 3, 2))
    assert ctx.tokens.dtype == z.dtype == torch.bfloat16 and z.shape == (2, 4, 32)
    assert torch.nn.functional.cosine_similarity(ctx.tokens.float(), ref.tokens, dim=-1).min() > 0.98
