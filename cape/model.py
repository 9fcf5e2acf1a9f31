"""The CAPE model (paper Section 3.2, Appendix A); its transformer blocks are in cape.blocks.

Shapes: B batch, N candidates, H horizon, T context tokens, d width, A action dim.

    images (B, h, w, 3) uint8 --encoder--> v_t (B, T, e) --in_proj, enc_ctx--> c_t (B, T, d)
    actions (B, N, H, A) --Linear + pos--> q (B, N, H, d) --decoder(q, c_t)--> z_hat (B, N, H, d)
    empty-action query (1, d) --decoder(., c_t)--> state token z (B, d)
    z --projection head g--> u, unit vectors (.., proj_dim)

Quick start:

    >>> import torch
    >>> from cape import CapeConfig, CapeModel
    >>> model = CapeModel(CapeConfig.preset("tiny"))
    >>> ctx = model.context(torch.zeros(2, 32, 32, 3, dtype=torch.uint8))
    >>> model.predict(ctx, torch.zeros(2, 8, 3, 2)).shape          # 8 candidates, horizon 3
    torch.Size([2, 8, 3, 32])
    >>> model.project(model.encode_state(ctx)).shape
    torch.Size([2, 16])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from cape.blocks import KV, ContextBlock, DecoderBlock
from cape.config import CapeConfig
from cape.contract import ActionContract
from cape.dynamics import MAX_ROLLOUT, StateDynamics
from cape.encoders import build_encoder
from cape.errors import CapeInputError
from cape.fused import GeluMLP, forget
from cape.heads import FrameDecoder, PatchDecoder
from cape.inverse import InverseDynamics
from cape.keypoints import KeypointNet, keypoint_names
from cape.state import state_from_features

__all__ = ["CapeModel", "Context", "keypoint_state_names"]


@dataclass
class Context:
    """What is computed once per image and shared by every candidate and CEM iteration."""

    tokens: torch.Tensor  # c_t: (B, T, d)
    # Per decoder layer, cross-attention keys and values (B, heads, T, head_dim); None = recompute per call.
    kv: list[KV] | None = None
    # (B, S) the state the dynamics head starts from, read from the state token on the first `predict_pose`
    pose: torch.Tensor | None = None
    # (B, S) what the keypoint dynamics head starts from (`CapeModel.keypoint_state`), on the first
    # `predict_keypoints`: with `keypoint_with_state` it decodes the state token, once per context
    keypoint_start: torch.Tensor | None = None
    # (B, K, 2) the keypoint net's points of the images (cape.keypoints), where the model has one
    keypoints: torch.Tensor | None = None

    @property
    def batch(self) -> int:
        return self.tokens.shape[0]

    def layer_kv(self, layer: int) -> KV | None:
        """Decoder layer `layer`'s cached keys and values, or None when they are recomputed per call."""
        return None if self.kv is None else self.kv[layer]

    def uncached(self) -> Context:
        """The same context without K/V: `predict` then recomputes them for every candidate (the naive path)."""
        return Context(self.tokens)

    def select(self, index: torch.Tensor | slice) -> Context:
        """Rows `index` of the batch, K/V included."""
        kv = None if self.kv is None else [(k[index], v[index]) for k, v in self.kv]
        points = None if self.keypoints is None else self.keypoints[index]
        return Context(self.tokens[index], kv, keypoints=points)

    @staticmethod
    def concat(parts: list[Context]) -> Context:
        """Contexts concatenated along the batch: tokens, K/V where every part has them, keypoints likewise."""
        if len(parts) == 1:
            return parts[0]
        kv = None
        if all(c.kv is not None for c in parts):
            kv = [(torch.cat([c.kv[i][0] for c in parts]), torch.cat([c.kv[i][1] for c in parts]))  # type: ignore[index]
                  for i in range(len(parts[0].kv or []))]
        points = torch.cat([c.keypoints for c in parts]) if all(c.keypoints is not None for c in parts) else None
        return Context(torch.cat([c.tokens for c in parts]), kv, keypoints=points)


class CapeModel(nn.Module):
    """CAPE: `context(images)` once, then `predict(ctx, actions)` for any number of candidates.

        model = CapeModel(CapeConfig.preset("demo"))          # random weights
        model = load_checkpoint(PUSHT_CHECKPOINT)              # the bundled PushT model: weights, action statistics
        ctx = model.context(frames)                            # frames: (B, h, w, 3) uint8, any size
        z = model.predict(ctx, model.normalize_actions(raw))   # raw: (B, N, H, A) -> (B, N, H, d)
        cost = 1 - (model.project(z[:, :, -1]) * model.project(model.encode_state(goal_ctx))[:, None]).sum(-1)
    """

    def __init__(self, config: CapeConfig, pretrained: bool = False) -> None:
        super().__init__()
        cfg = self.config = config
        d = cfg.d_model
        self.encoder = build_encoder(cfg, pretrained=pretrained)
        self.in_proj = nn.Linear(cfg.encoder_dim, d)
        self.ctx_blocks = nn.ModuleList(ContextBlock(cfg) for _ in range(cfg.n_ctx_layers))
        self.ctx_ln = nn.LayerNorm(d)
        self.action_proj = nn.Linear(cfg.action_dim, d)
        self.empty_query = nn.Parameter(torch.zeros(1, d))
        self.pos = nn.Parameter(torch.zeros(cfg.horizon + 1, d))  # index 0: the empty query, 1..H: actions
        self.dec_blocks = nn.ModuleList(DecoderBlock(cfg) for _ in range(cfg.n_dec_layers))
        self.dec_ln = nn.LayerNorm(d)
        self.head = GeluMLP(d, cfg.proj_hidden, cfg.proj_dim)
        if cfg.state_features:  # auxiliary state head s(z): standardised state features (cape.state)
            nf = len(cfg.state_features)
            self.state_head = GeluMLP(d, cfg.state_hidden, nf)
            self.register_buffer("state_mean", torch.zeros(nf))
            self.register_buffer("state_std", torch.ones(nf))
        if cfg.dynamics_frame:  # state dynamics head f(s, a) -> s' (cape.dynamics), fitted by `cape fit-dynamics`
            self.dynamics = StateDynamics(cfg.dynamics_frame, cfg.dynamics_state, cfg.action_dim,
                                          cfg.dynamics_hidden, cfg.dynamics_layers)
        if cfg.recon_size:  # frame decoder: redraws the frame a token describes (`cape train --recon-weight`)
            self.recon = FrameDecoder(cfg)
        if cfg.recon_patches:  # and each context token its own patch of it
            self.recon_patches = PatchDecoder(cfg)
        if cfg.keypoints:  # K points that follow what moves (cape.keypoints), `cape fit-keypoints`
            self.keypoints = KeypointNet(cfg.keypoints, cfg.keypoint_width)
        if cfg.keypoint_dynamics_hidden:  # how the points move (cape.dynamics), `cape fit-dynamics --keypoints`
            self.keypoint_dynamics = StateDynamics("residual", keypoint_state_names(cfg), cfg.action_dim,
                                                   cfg.keypoint_dynamics_hidden, cfg.keypoint_dynamics_layers)
        if cfg.inverse_hidden:  # inverse dynamics (s_t, s_goal, h) -> actions (cape.inverse), `cape fit-inverse`
            self.inverse = InverseDynamics(cfg.plan_state_dim, cfg.horizon, cfg.action_dim, cfg.inverse_hidden,
                                           cfg.inverse_layers)
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))
        self.register_buffer("pixel_mean", torch.tensor(self.encoder.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(self.encoder.std).view(1, 3, 1, 1), persistent=False)
        self.action_contract: ActionContract | None = None  # what the actions mean; set_action_contract
        nn.init.normal_(self.empty_query, std=0.02)
        nn.init.normal_(self.pos, std=0.02)

    # --- images -> context -------------------------------------------------------------------------------

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """images: (B, h, w, 3) uint8 camera frames -> (B, 3, S, S) normalised for the encoder."""
        _check_images(images)
        x = images.to(self.pixel_mean.device).permute(0, 3, 1, 2).float() / 255.0
        size = self.config.image_size
        if x.shape[-2:] != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        return (x - self.pixel_mean) / self.pixel_std

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """images: (B, h, w, 3) uint8 -> encoder tokens v_t (B, T, encoder_dim). Cacheable when frozen."""
        return self.encoder(self.preprocess(images).to(self.dtype))

    def context(self, images: torch.Tensor) -> Context:
        """images: (B, h, w, 3) uint8 -> Context with c_t (B, T, d), every decoder layer's K/V and, with a
        keypoint net, the images' keypoints (B, K, 2)."""
        x = self.preprocess(images).to(self.dtype)
        ctx = self.context_from_features(self.encoder(x))
        if self.config.keypoints:
            ctx.keypoints = self.keypoints(x)
        return ctx

    def context_from_features(self, feats: torch.Tensor) -> Context:
        """feats: (B, T, encoder_dim) encoder tokens -> Context."""
        x = self.in_proj(feats.to(self.dtype))
        for blk in self.ctx_blocks:
            x = blk(x)
        tokens = self.ctx_ln(x)
        return Context(tokens, [blk.cross_attn.kv(tokens) for blk in self.dec_blocks])

    # --- context + actions -> future state tokens -------------------------------------------------------

    def predict(self, ctx: Context, actions: torch.Tensor) -> torch.Tensor:
        """Normalised actions (B, H, A) or (B, N, H, A) -> z_hat (B, [N,] H, d), all H steps in one pass."""
        q = self._action_queries(self._check_actions(ctx, actions))  # (B, N, H, d)
        B, N, H, d = q.shape
        z = self._decode(q.reshape(B * N, H, d), ctx).view(B, N, H, d)
        return z[:, 0] if actions.dim() == 3 else z

    def predict_final(self, ctx: Context, actions: torch.Tensor) -> torch.Tensor:
        """Only the last step: actions (B, H, A) or (B, N, H, A) -> z_hat_{t+H} (B, [N,] d).

        Equals `predict(ctx, actions)[..., -1, :]`; the last decoder layer computes the final query alone
        (the causal earlier steps never read it), ~10 % less work for a cost on the final step.
        """
        z = self.decode_final(ctx, self._check_actions(ctx, actions))
        return z[:, 0] if actions.dim() == 3 else z

    def decode_final(self, ctx: Context, actions: torch.Tensor) -> torch.Tensor:
        """`predict_final` on actions already checked, (B, N, H, A) -> (B, N, d). The forward alone, which
        torch.compile and the exporters trace: the checks' data-dependent `isfinite(...).all()` would break
        the graph in two."""
        q = self._action_queries(actions)
        B, N, H, d = q.shape
        last = len(self.dec_blocks) - 1
        x = self._through(q.reshape(B * N, H, d), ctx, last)
        return self.dec_ln(self.dec_blocks[last].forward_last(x, ctx.tokens, ctx.layer_kv(last))).view(B, N, d)

    def _action_queries(self, actions: torch.Tensor) -> torch.Tensor:
        """Checked normalised actions (B, N, H, A) -> action queries plus temporal position (B, N, H, d)."""
        return self.action_proj(actions.to(self.dtype)) + self.pos[1 : actions.shape[2] + 1]

    def encode_state(self, ctx: Context) -> torch.Tensor:
        """The empty-action query decoded against c_t: the state token (B, d)."""
        q = (self.empty_query + self.pos[0]).expand(ctx.batch, 1, -1)  # (B, 1, d)
        return self._decode(q, ctx)[:, 0]

    def plan_state(self, ctx: Context) -> torch.Tensor:
        """What the inverse head reads of a frame: the state token, then its keypoints' (x, y) where the model has
        a keypoint net -> (B, plan_state_dim)."""
        z = self.encode_state(ctx)
        return torch.cat([z, self.context_keypoints(ctx).to(z.dtype)], -1) if self.config.keypoints else z

    def project(self, z: torch.Tensor) -> torch.Tensor:
        """z: (..., d) -> u = g(z) / |g(z)|, unit vectors (..., proj_dim)."""
        return F.normalize(self.head(z), dim=-1)

    def read_state(self, z: torch.Tensor) -> torch.Tensor:
        """z: (..., d) state or predicted tokens -> (..., F) standardised state features (`state_features`)."""
        if not self.config.state_features:
            raise CapeInputError("this model has no state head (config.state_features is empty); train one with "
                                 "`cape train --state-weight W` on data with a state column", "space")
        return self.state_head(z)

    def reconstruct(self, z: torch.Tensor) -> torch.Tensor:
        """z: (..., d) state or predicted tokens -> (..., C, S, S) the frame in the encoder's normalised pixels
        (channels 0-2), then with `recon_orient` its oriented-gradient map (3-5)."""
        if not self.config.recon_size:
            raise CapeInputError("this model has no frame decoder (config.recon_size is 0); train one with "
                                 "`cape train --recon-weight W`", "recon")
        return self.recon(z)

    def propose(self, z: torch.Tensor, goal: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """Plan states z, goal (B, plan_state_dim) (`plan_state`) and step counts (B,) in 1..H -> the inverse
        head's normalised actions (B, H, A) from z to the goal in that many steps (rows past a count: not
        trained)."""
        if not self.config.inverse_hidden:
            raise CapeInputError("this model has no inverse dynamics head (config.inverse_hidden is 0); fit one "
                                 "with `cape fit-inverse`", "planner")
        return self.inverse(z, goal, steps)

    def read_pose(self, z: torch.Tensor, names: tuple[str, ...] | None = None) -> torch.Tensor:
        """z: (..., d) state tokens -> the raw state (..., S) of `names` (default: the state the dynamics head
        rolls, `dynamics_state`), fp32."""
        features = self.read_state(z).float() * self.state_std.float() + self.state_mean.float()
        return state_from_features(features, self.config.state_features, names or self.config.dynamics_state)

    def predict_pose(self, ctx: Context, actions: torch.Tensor) -> torch.Tensor:
        """Normalised actions (B, N, H, A) -> the states after each (B, N, H, S): the current state read from
        the context's state token, rolled out by the dynamics head."""
        acts = self._check_actions(ctx, actions, MAX_ROLLOUT)
        if not self.config.dynamics_frame:
            raise CapeInputError("this model has no dynamics head (config.dynamics_frame is empty); fit one with "
                                 "`cape fit-dynamics`", "space")
        if ctx.pose is None:  # once per context, not once per CEM iteration
            ctx.pose = self.read_pose(self.encode_state(ctx))
        return self.dynamics.rollout(ctx.pose, self.denormalize_actions(acts.float()))

    def predict_keypoints(self, ctx: Context, actions: torch.Tensor) -> torch.Tensor:
        """Normalised actions (B, N, H, A) -> the keypoints after each (B, N, H, 2K): the context's points rolled
        out by the keypoint dynamics head."""
        acts = self._check_actions(ctx, actions, MAX_ROLLOUT)
        if not self.config.keypoint_dynamics_hidden:
            raise CapeInputError("this model has no keypoint dynamics head (config.keypoint_dynamics_hidden is 0); "
                                 "fit one with `cape fit-dynamics --keypoints`", "space")
        if ctx.keypoint_start is None:  # once per context, not once per CEM iteration
            ctx.keypoint_start = self.keypoint_state(ctx)
        return self.keypoint_dynamics.rollout(ctx.keypoint_start, self.denormalize_actions(acts.float()))

    def keypoint_state(self, ctx: Context) -> torch.Tensor:
        """What the keypoint dynamics head rolls out from a context, (B, S) fp32 in `keypoint_state_names` order:
        its keypoints, then with `keypoint_with_state` the state head's standardised features of its state token."""
        points = self.context_keypoints(ctx)
        if not self.config.keypoint_with_state:
            return points
        return torch.cat([points, self.read_state(self.encode_state(ctx)).float()], -1)

    def context_keypoints(self, ctx: Context) -> torch.Tensor:
        """The context's keypoints as (B, 2K) fp32 (`keypoint_names` order), or a CapeInputError with the fix."""
        if not self.config.keypoints or ctx.keypoints is None:
            raise CapeInputError("no keypoints in this context: the model needs a keypoint net (`cape "
                                 "fit-keypoints`) and the context its images (`model.context(images)`)", "context")
        return ctx.keypoints.flatten(1).float()

    def set_state_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """mean, std: (F,) of the raw state features; the head predicts (features - mean) / std."""
        self.state_mean.copy_(mean)
        self.state_std.copy_(torch.where(std < 1e-6, torch.ones_like(std), std))

    def _decode(self, x: torch.Tensor, ctx: Context) -> torch.Tensor:
        """x: (B * N, L, d) queries -> (B * N, L, d) predicted state tokens."""
        return self.dec_ln(self._through(x, ctx, len(self.dec_blocks)))

    def _through(self, x: torch.Tensor, ctx: Context, layers: int) -> torch.Tensor:
        """x: (B * N, L, d) through the first `layers` decoder blocks -> same shape."""
        for i in range(layers):
            x = self.dec_blocks[i](x, ctx.tokens, ctx.layer_kv(i))
        return x

    # --- action normalisation (statistics stored in the checkpoint) --------------------------------------

    def normalize_actions(self, raw: torch.Tensor) -> torch.Tensor:
        """raw: (..., A) in the data's units -> (..., A) zero-mean, unit-variance."""
        return (raw - self.action_mean) / self.action_std

    def denormalize_actions(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., A) normalised -> (..., A) raw units."""
        return x * self.action_std + self.action_mean

    def set_action_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """mean, std: (A,). std entries below 1e-6 are raised to 1 so constant dimensions stay finite."""
        if mean.shape != (self.config.action_dim,) or std.shape != mean.shape:
            raise CapeInputError(f"action stats must be ({self.config.action_dim},), got {tuple(mean.shape)} "
                                 f"and {tuple(std.shape)}", field="action_stats")
        self.action_mean.copy_(mean)
        self.action_std.copy_(torch.where(std < 1e-6, torch.ones_like(std), std))

    def set_action_contract(self, contract: ActionContract | None) -> None:
        """Record the training data's action contract (stored in the checkpoint, reported by the server)."""
        if contract is not None and len(contract.low) != self.config.action_dim:
            raise CapeInputError(f"action contract has {len(contract.low)} bounds, the model's actions "
                                 f"{self.config.action_dim} dims", field="action_contract")
        self.action_contract = contract

    @property
    def dtype(self) -> torch.dtype:
        """The weights' dtype: images, features and actions are cast to it; outputs come in it."""
        return self.in_proj.weight.dtype

    def cast(self, dtype: torch.dtype) -> CapeModel:
        """Weights to `dtype` in place (e.g. bf16 for inference: no per-call autocast casts); returns self.

        The action statistics stay fp32, so raw <-> normalised conversions and CEM's refit keep full precision;
        so do the dynamics heads' statistics, and the states they roll out (only their MLPs take `dtype`).
        """
        forget(self)  # the packed copies of the old weights (cape.fused) would keep them alive
        self.to(dtype)
        for head in self.dynamics_heads():
            head.cast(dtype)
        stats = ("action_mean", "action_std") + (("state_mean", "state_std") if self.config.state_features else ())
        for name in stats:
            setattr(self, name, getattr(self, name).float())  # a registered buffer stays registered
        return self

    def dynamics_heads(self) -> list[StateDynamics]:
        """The state dynamics heads this model has: `dynamics`, `keypoint_dynamics`, either, both or none."""
        return [m for m in self.children() if isinstance(m, StateDynamics)]

    def dynamics_parameters(self) -> int:
        """Parameters of everything but the observation encoder when it is frozen (paper: 21.3 M)."""
        skip = {id(p) for p in self.encoder.parameters()} if self.encoder.frozen else set()
        return sum(p.numel() for p in self.parameters() if id(p) not in skip)

    def _check_actions(self, ctx: Context, actions: torch.Tensor, max_horizon: int | None = None) -> torch.Tensor:
        """(B, H, A) or (B, N, H, A) -> (B, N, H, A), H at most `max_horizon` (default: the decoder's)."""
        cfg = self.config
        limit = max_horizon or cfg.horizon
        if not isinstance(actions, torch.Tensor) or not actions.is_floating_point():
            raise CapeInputError("actions must be a floating-point tensor (B, H, A) or (B, N, H, A)", "actions")
        if actions.dim() not in (3, 4):
            raise CapeInputError(f"actions must be (B, H, A) or (B, N, H, A), got shape {tuple(actions.shape)}",
                                 "actions")
        acts = actions if actions.dim() == 4 else actions[:, None]
        B, _, H, A = acts.shape
        if ctx.batch != B:
            raise CapeInputError(f"actions batch {B} != context batch {ctx.batch}", "actions")
        if cfg.action_dim != A:
            raise CapeInputError(f"action dimension {A} != model's action_dim {cfg.action_dim}", "actions")
        if not 1 <= H <= limit:
            raise CapeInputError(f"horizon {H} outside [1, {limit}] (the model's max horizon)", "actions")
        if not torch.isfinite(acts).all():
            raise CapeInputError("actions contain NaN or Inf", "actions")
        return acts


def _check_images(images: torch.Tensor) -> None:
    if not isinstance(images, torch.Tensor):
        raise CapeInputError(f"images must be a torch.Tensor, got {type(images).__name__}", "images")
    if images.dtype != torch.uint8:
        raise CapeInputError(f"images must be uint8 (B, H, W, 3), got dtype {images.dtype}", "images")
    if images.dim() != 4 or images.shape[-1] != 3:
        raise CapeInputError(f"images must be (B, H, W, 3), got shape {tuple(images.shape)}", "images")
    if images.shape[0] == 0 or min(images.shape[1:3]) < 1:
        raise CapeInputError(f"images must be non-empty, got shape {tuple(images.shape)}", "images")


def keypoint_state_names(config: CapeConfig) -> tuple[str, ...]:
    """The names of `CapeModel.keypoint_state`'s columns: the keypoints' (x, y), then the state features it carries."""
    return keypoint_names(config.keypoints) + (config.state_features if config.keypoint_with_state else ())
