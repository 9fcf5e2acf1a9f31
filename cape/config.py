"""Model configuration: one frozen, validated dataclass and its named presets.

    >>> from cape import CapeConfig
    >>> cfg = CapeConfig.preset("demo")
    >>> cfg.replace(horizon=3).horizon
    3
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass
from typing import Any, Literal

EncoderKind = Literal["dinov2", "conv"]


# What the frame decoder draws: the colour frame, then with `recon_orient` its oriented-gradient map (cos 2θ,
# sin 2θ and the magnitude; cape.train.frame_targets.oriented_gradients).
COLOUR_CHANNELS = 3
ORIENT_CHANNELS = 3
MAX_KEYPOINTS = 64

@dataclass(frozen=True)
class CapeConfig:
    """Every size and switch of a CAPE model (paper Section 3.2, Appendix A)."""

    name: str = "custom"
    # Observation encoder. "dinov2": frozen transformers.Dinov2Model; "conv": a small trainable stem.
    encoder: EncoderKind = "conv"
    # Hugging Face id or a local folder with config.json + weights; used only by the dinov2 encoder.
    dinov2_source: str = "facebook/dinov2-small"
    # Side of the square image the encoder sees; frames of any size are resized to it.
    image_size: int = 64
    # Width of the encoder's output tokens (DINOv2-S: 384).
    encoder_dim: int = 128
    # Conv encoder only: channels of its stages; each stage halves the resolution.
    conv_channels: tuple[int, ...] = (32, 64, 128)
    d_model: int = 128
    n_heads: int = 4
    n_ctx_layers: int = 2  # visual context encoder depth; 0 is the "no context encoder" ablation
    n_dec_layers: int = 4  # parallel action-query decoder depth
    mlp_ratio: int = 4
    horizon: int = 5  # longest action sequence the decoder accepts (paper: H = 5)
    action_dim: int = 2
    # Projection head g: hidden width of its MLP and the width of the unit vectors it returns.
    proj_hidden: int = 256
    proj_dim: int = 128
    temperature: float = 0.07  # InfoNCE temperature tau (paper: fixed at 0.07)
    dropout: float = 0.0
    action_names: tuple[str, ...] = ("dx", "dy")
    # Auxiliary state head: the features it regresses from state and predicted tokens (cape.state);
    # empty = no head (the paper's model).
    state_features: tuple[str, ...] = ()
    state_hidden: int = 256
    # State dynamics head (cape.dynamics): the frame it sees the state in, and the state it rolls forward
    # (the dataset's state names, read from the state head's features); "" = no head (the paper's model).
    dynamics_frame: str = ""
    dynamics_state: tuple[str, ...] = ()
    dynamics_hidden: int = 256
    dynamics_layers: int = 3
    # Frame decoder (cape.heads.FrameDecoder): the side of the frame it redraws from a state or predicted token,
    # trained by `cape train --recon-weight W` so that tokens keep every object in view; 0 = no decoder.
    recon_size: int = 0
    recon_width: int = 64  # channels of its first (4 x 4) stage, halved at each doubling
    # Patch decoder (cape.heads.PatchDecoder): each context token redraws its own patch of the recon_size
    # frame, so the encoder keeps local shape (a T's bars) where the single state token cannot yet.
    recon_patches: bool = False
    # The frame decoder also redraws the frame's oriented-gradient map (cape.train.frame_targets.oriented_gradients:
    # 3 more channels), where a blob at an object's place scores nothing unless its edges point the right way.
    recon_orient: bool = False
    # Inverse dynamics head (cape.inverse): hidden width of its MLP over (z_t, z_goal, steps), fitted by
    # `cape fit-inverse` on frames and actions alone; 0 = no head (the paper's model).
    inverse_hidden: int = 0
    inverse_layers: int = 3
    # Keypoint net (cape.keypoints): K image points that follow what moves, fitted by `cape fit-keypoints` on
    # frames alone; the inverse head reads them beside the state token (`plan_state_dim`). 0 = no net.
    keypoints: int = 0
    keypoint_width: int = 64  # channels of the net's convs
    # Keypoint dynamics head (cape.dynamics, the residual frame over the points): how the K points move under an
    # action, fitted by `cape fit-dynamics --keypoints` on the net's points of the frames; the "keypoints" cost
    # space plans with it. 0 = no head.
    keypoint_dynamics_hidden: int = 0
    keypoint_dynamics_layers: int = 3
    # the keypoint dynamics head also rolls the state head's features out beside the points, and the "keypoints"
    # space counts them: the robot's own state, which a dataset records and a point may miss (a small pusher)
    keypoint_with_state: bool = False

    def __post_init__(self) -> None:
        _positive(self, "image_size", "encoder_dim", "d_model", "n_heads", "n_dec_layers",
                  "mlp_ratio", "horizon", "action_dim", "proj_hidden", "proj_dim", "state_hidden",
                  "dynamics_hidden", "dynamics_layers", "inverse_layers")
        if self.inverse_hidden < 0:
            raise ValueError(f"inverse_hidden={self.inverse_hidden}: must be >= 0 (0 = no inverse head)")
        self._check_keypoints()
        if self.encoder not in ("dinov2", "conv"):
            raise ValueError(f"encoder={self.encoder!r}: expected 'dinov2' or 'conv'")
        if self.n_ctx_layers < 0:
            raise ValueError(f"n_ctx_layers={self.n_ctx_layers}: must be >= 0")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model={self.d_model} is not divisible by n_heads={self.n_heads}")
        if not 0.0 < self.temperature <= 10.0:
            raise ValueError(f"temperature={self.temperature}: must be in (0, 10]")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout={self.dropout}: must be in [0, 1)")
        if len(self.action_names) != self.action_dim:
            raise ValueError(f"action_names has {len(self.action_names)} names, action_dim={self.action_dim}")
        if self.dynamics_frame:
            self._check_dynamics()
        if self.recon_size:
            self._check_recon()
        elif self.recon_patches or self.recon_orient:
            raise ValueError("recon_patches and recon_orient need a frame decoder: set recon_size (e.g. 32)")
        if self.encoder == "conv":
            self._check_conv()
        elif self.image_size % 14:
            raise ValueError(f"image_size={self.image_size}: DINOv2 needs a multiple of its patch size 14")

    def _check_conv(self) -> None:
        if not self.conv_channels or any(c <= 0 for c in self.conv_channels):
            raise ValueError(f"conv_channels={self.conv_channels}: need one or more positive widths")
        stride = 2 ** len(self.conv_channels)
        if self.image_size % stride:
            raise ValueError(f"image_size={self.image_size} is not divisible by the conv stride {stride}")
        if self.conv_channels[-1] != self.encoder_dim:
            raise ValueError(f"conv_channels[-1]={self.conv_channels[-1]} must equal encoder_dim={self.encoder_dim}")

    def _check_keypoints(self) -> None:
        if not 0 <= self.keypoints <= MAX_KEYPOINTS:
            raise ValueError(f"keypoints={self.keypoints}: must be in [0, {MAX_KEYPOINTS}] (0 = no keypoint net)")
        if self.keypoint_dynamics_hidden < 0 or self.keypoint_dynamics_layers < 1:
            raise ValueError(f"keypoint_dynamics_hidden={self.keypoint_dynamics_hidden} must be >= 0 and "
                             f"keypoint_dynamics_layers={self.keypoint_dynamics_layers} >= 1")
        if self.keypoint_dynamics_hidden and not self.keypoints:
            raise ValueError("keypoint_dynamics_hidden needs a keypoint net: set keypoints (`cape fit-keypoints`)")
        if self.keypoint_with_state and not (self.keypoint_dynamics_hidden and self.state_features):
            raise ValueError("keypoint_with_state needs a keypoint dynamics head and a state head (state_features)")
        if self.keypoints and (self.keypoint_width < 8 or self.keypoint_width % 8 or self.image_size % 4):
            raise ValueError(f"keypoint_width={self.keypoint_width} must be a multiple of 8 and image_size="
                             f"{self.image_size} of 4 (the keypoint net's heatmaps are a quarter of its side)")

    def _check_dynamics(self) -> None:
        if not self.state_features or not self.dynamics_state:
            raise ValueError(f"dynamics_frame={self.dynamics_frame!r} needs a state head (state_features) and the "
                             f"state it rolls (dynamics_state), got {len(self.state_features)} features and "
                             f"{len(self.dynamics_state)} state names")

    def _check_recon(self) -> None:
        size, stages = self.recon_size, self.recon_stages
        if size < 8 or 4 * 2 ** stages != size:
            raise ValueError(f"recon_size={size}: must be 4 x a power of two, at least 8 (8, 16, 32, 64, ...)")
        if self.recon_patches and (self.encoder != "conv" or size % math.isqrt(self.num_tokens)):
            raise ValueError(f"recon_patches needs a conv encoder whose {self.num_tokens} tokens tile the "
                             f"recon_size={size} frame")
        if size > 128 or self.recon_width < 2 ** stages:
            raise ValueError(f"recon_size={size} must be <= 128 and recon_width={self.recon_width} >= {2 ** stages} "
                             "(halved at each of its doublings)")

    @property
    def plan_state_dim(self) -> int:
        """Width of what the inverse head reads of a frame: the state token, then the (x, y) of each keypoint."""
        return self.d_model + 2 * self.keypoints

    @property
    def recon_channels(self) -> int:
        """Channels the frame decoder draws: the colour frame, then its oriented-gradient map with `recon_orient`."""
        return COLOUR_CHANNELS + (ORIENT_CHANNELS if self.recon_orient else 0)

    @property
    def recon_stages(self) -> int:
        """Doublings from the frame decoder's 4 x 4 grid to `recon_size`."""
        return max(self.recon_size // 4, 1).bit_length() - 1

    @property
    def head_dim(self) -> int:
        return self.d_model // self.n_heads

    @property
    def num_tokens(self) -> int:
        """Context tokens T per image."""
        if self.encoder == "dinov2":
            return (self.image_size // 14) ** 2 + 1  # patches + CLS
        return (self.image_size // 2 ** len(self.conv_channels)) ** 2

    def replace(self, **changes: Any) -> CapeConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["conv_channels"] = list(self.conv_channels)
        out["action_names"] = list(self.action_names)
        out["state_features"] = list(self.state_features)
        out["dynamics_state"] = list(self.dynamics_state)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CapeConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown config fields {unknown}; known: {sorted(known)}")
        data = dict(data)
        for key in ("conv_channels", "action_names", "state_features", "dynamics_state"):
            if key in data:
                data[key] = tuple(data[key])
        return cls(**data)

    @classmethod
    def preset(cls, name: str) -> CapeConfig:
        """A named preset: `paper`, `demo` or `tiny`."""
        if name not in PRESETS:
            hint = difflib.get_close_matches(name, PRESETS, n=1)
            extra = f"; did you mean {hint[0]!r}?" if hint else ""
            raise ValueError(f"unknown preset {name!r} (choose from {sorted(PRESETS)}){extra}")
        return PRESETS[name]


def _positive(cfg: CapeConfig, *names: str) -> None:
    for n in names:
        value = getattr(cfg, n)
        if not isinstance(value, int) or value <= 0:
            raise ValueError(f"{n}={value!r}: must be a positive integer")


PRESETS: dict[str, CapeConfig] = {
    # Paper, Appendix A: frozen DINOv2 ViT-S/14 at 224 px, d = 384, 3 context + 6 decoder layers, 8 heads.
    "paper": CapeConfig(
        name="paper", encoder="dinov2", image_size=224, encoder_dim=384, d_model=384, n_heads=8,
        n_ctx_layers=3, n_dec_layers=6, mlp_ratio=4, horizon=5, action_dim=7,
        proj_hidden=2048, proj_dim=384,
        action_names=("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"),
    ),
    # CPU demo: trainable conv stem at 64 px (8x8 tokens), sized to train and plan on 2 cores.
    "demo": CapeConfig(
        name="demo", encoder="conv", image_size=64, encoder_dim=128, conv_channels=(32, 64, 128),
        d_model=128, n_heads=4, n_ctx_layers=2, n_dec_layers=4, horizon=5, action_dim=2,
        proj_hidden=256, proj_dim=128,
    ),
    # Tests: seconds to build and run.
    "tiny": CapeConfig(
        name="tiny", encoder="conv", image_size=16, encoder_dim=16, conv_channels=(8, 16),
        d_model=32, n_heads=2, n_ctx_layers=1, n_dec_layers=2, horizon=4, action_dim=2,
        proj_hidden=32, proj_dim=16,
    ),
}
