"""The state dynamics head: how the state moves under an action, learned from a dataset's state column.

CAPE's decoder predicts latent tokens, and its state head (cape.state) reads the state from a token. This
head rolls a state forward, s_{t+1} = f(s_t, a_t): a small MLP trained on the dataset's `state` and
`actions` columns alone — no images, so minutes on a CPU (`cape fit-dynamics`, cape/train/dynamics.py).
The cost space "dynamics" (cape/plan/costs.py) plans with it from images: the state head reads the state
of the current frame and of the goal frame, CEM rolls every candidate out with f, and the frame's distance
scores where it ends.

How f sees a state is its *frame*, registered by name (`register_frame`; the frame of a dataset is the one
registered for its generator, else `residual`): what f is given, how its output updates the state, and the
distance to a goal. `residual` fits any data: the state (angles as sin/cos) and the action in, the change of
each dimension out. PushT's (cape/envs/pusht/dynamics.py) works in the block's own frame, so a push learnt at one
pose is known at every other, and measures the distance with the success test's terms.

    >>> import torch
    >>> f = StateDynamics("residual", state_names=("x", "y"), action_dim=2, hidden=32, layers=2)
    >>> f.rollout(torch.zeros(3, 2), torch.zeros(3, 8, 4, 2)).shape   # B 3, N 8 candidates, H 4 steps
    torch.Size([3, 8, 4, 2])
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Protocol

import torch
from torch import nn

from cape.errors import CapeInputError
from cape.fused import linear, linear_gelu
from cape.plugins import discover_environments
from cape.state import is_angle

__all__ = ["MAX_ROLLOUT", "DynamicsFrame", "Residual", "StateDynamics", "frame_for", "frame_names", "get_frame",
           "register_frame", "require_layout", "wrap_angle"]

# Steps a dynamics rollout may plan: the MLP is not bound to the decoder's horizon, and B x N x H x S floats
# stay small (one plan of N 300 x H 20 x 7: 168 KB)
MAX_ROLLOUT = 20


def wrap_angle(x: torch.Tensor) -> torch.Tensor:
    """Angles (any shape) to [-pi, pi)."""
    return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


class DynamicsFrame(Protocol):
    """How the dynamics MLP sees a state. A frame is built for a state layout and an action width
    (`FrameFactory`), refusing one it cannot describe with a CapeInputError. Shapes: state (..., S), action
    (..., A) raw units."""

    widths: tuple[int, int]  # (I, O): the MLP's input and output widths

    def inputs(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """-> (..., I), before the head's standardisation."""

    def targets(self, state: torch.Tensor, action: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
        """-> (..., O): what the MLP predicts for the move state -> after, before standardisation."""

    def apply(self, state: torch.Tensor, action: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """out (..., O) -> the next state (..., S)."""

    def errors(self, state: torch.Tensor, goal: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """-> (..., S) per-dimension errors in the units the task is judged in (`scale`: (S,) the data's state
        std)."""

    def distance(self, state: torch.Tensor, goal: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """-> (...) the planning cost of ending at `state`."""


def require_layout(frame: str, state_names: tuple[str, ...], action_dim: int, layout: tuple[str, ...],
                   action_width: int) -> None:
    """A frame made for one state layout and action width refuses any other, naming the fix (`residual` fits
    any data)."""
    if tuple(state_names) != layout or action_dim != action_width:
        raise CapeInputError(f"the {frame} dynamics frame needs state {list(layout)} and {action_width}-D actions, "
                             f"got {list(state_names)} and {action_dim}-D (fit with --frame residual)", "dynamics")


class Residual:
    """Any data: standardised state (angles as sin/cos) and action in, each dimension's change out; the
    distance is the mean squared error in the data's standard deviations."""

    def __init__(self, state_names: tuple[str, ...], action_dim: int) -> None:
        if not state_names or action_dim < 1:
            raise CapeInputError(f"dynamics needs a state and an action, got {len(state_names)} state dimensions and "
                                 f"action_dim={action_dim}", "dynamics")
        flags = [is_angle(n) for n in state_names]
        self.angles = torch.tensor(flags, dtype=torch.bool)
        self.any_angle = any(flags)  # from the names, not the tensor: a blueprint is built on the meta device
        self.widths = (len(state_names) + sum(flags) + action_dim, len(state_names))

    def inputs(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if not self.any_angle:  # keypoints: the masked sin / cos would be five ops that change nothing, each step
            return torch.cat([state, action], -1)
        a = self.angles.to(state.device)
        return torch.cat([torch.where(a, torch.sin(state), state), torch.cos(state[..., a]), action], -1)

    def targets(self, state: torch.Tensor, action: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
        return self._wrap(after - state)

    def apply(self, state: torch.Tensor, action: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        return state + out

    def errors(self, state: torch.Tensor, goal: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        return self._wrap(state - goal) / scale

    def distance(self, state: torch.Tensor, goal: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        return (self.errors(state, goal, scale) ** 2).mean(-1)

    def _wrap(self, d: torch.Tensor) -> torch.Tensor:
        return torch.where(self.angles.to(d.device), wrap_angle(d), d)


FrameFactory = Callable[[tuple[str, ...], int], DynamicsFrame]  # (state names, action dim) -> the frame (its class)
_FRAMES: dict[str, FrameFactory] = {"residual": Residual}
_GENERATOR_FRAMES: dict[str, str] = {}  # dataset generator -> the frame its data is fitted in by default


def register_frame(name: str, factory: FrameFactory, generator: str | None = None) -> None:
    """Make `factory` the frame `name` (`cape fit-dynamics --frame name`); the default of `generator`'s data."""
    if name in _FRAMES and _FRAMES[name] is not factory:
        raise ValueError(f"dynamics frame {name!r} is registered already: pick another name")
    _FRAMES[name] = factory
    if generator:
        _GENERATOR_FRAMES[generator] = name


def frame_names() -> list[str]:
    discover_environments()
    return sorted(_FRAMES)


def frame_for(generator: str | None) -> str:
    """The frame a dataset from `generator` is fitted in: its registered one, else `residual`."""
    discover_environments()
    return _GENERATOR_FRAMES.get(generator or "", "residual")


def get_frame(name: str, state_names: tuple[str, ...], action_dim: int) -> DynamicsFrame:
    discover_environments()
    if name not in _FRAMES:
        raise CapeInputError(f"unknown dynamics frame {name!r}: known are {frame_names()}", "dynamics")
    return _FRAMES[name](state_names, action_dim)


class StateDynamics(nn.Module):
    """f(s, a) -> s': the frame's inputs, standardised, through an MLP whose standardised output the frame
    applies. The statistics are buffers (`set_stats`), so a checkpoint carries them."""

    def __init__(self, frame: str, state_names: tuple[str, ...], action_dim: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.state_names = tuple(state_names)
        self.frame = get_frame(frame, self.state_names, action_dim)
        n_in, n_out = self.frame.widths
        dims = [n_in] + [hidden] * layers
        mods: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            mods += [nn.Linear(a, b), nn.GELU()]
        self.net = nn.Sequential(*mods, nn.Linear(hidden, n_out))
        nn.init.zeros_(self.net[-1].weight)  # starts as "nothing moves but what the frame says"
        nn.init.zeros_(self.net[-1].bias)
        for name, width in (("in_mean", n_in), ("in_std", n_in), ("out_std", n_out), ("scale", len(state_names))):
            self.register_buffer(name, torch.zeros(width) if name == "in_mean" else torch.ones(width))

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """state (..., S), action (..., A) raw -> the next state (..., S).

        The state, the statistics and the frame's arithmetic keep the state's dtype (fp32); only the MLP runs in
        its weights' (bf16 after `CapeModel.cast`), on standardised inputs, for the change of one step."""
        x = (self.frame.inputs(state, action) - self.in_mean) / self.in_std
        change = self._mlp(x.to(self.net[0].weight.dtype)).to(state.dtype)
        return self.frame.apply(state, action, change * self.out_std)

    def cast(self, dtype: torch.dtype) -> StateDynamics:
        """The MLP's weights to `dtype` (bf16 rollouts: 1.3-1.4x faster plans, the same closed loop; docs/benchmarks.md,
        "Session 22"); the statistics stay fp32, and so do the states `forward` rolls out. Returns self."""
        self.float()
        self.net.to(dtype)
        return self

    def _mlp(self, x: torch.Tensor) -> torch.Tensor:
        """`self.net(x)`, each hidden layer's bias and GELU inside its GEMM where `cape.fused` may (inference on
        a CPU: a CEM rollout is this MLP on N candidates, H times per iteration)."""
        last = len(self.net) - 1  # Linear, GELU, ..., Linear: the GELUs are in `linear_gelu`
        for i in range(0, last, 2):  # integer indexing: a slice would build a new Sequential on every step
            x = linear_gelu(x, self.net[i])
        return linear(x, self.net[last])

    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """state (B, S), actions (B, N, H, A) raw -> the states after each action (B, N, H, S)."""
        s = state[:, None].expand(-1, actions.shape[1], -1)
        out = []
        for h in range(actions.shape[2]):
            s = self(s, actions[:, :, h])
            out.append(s)
        return torch.stack(out, 2)

    def distance(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """(..., S) against a broadcastable goal -> (...)."""
        return self.frame.distance(state, goal, self.scale)

    def errors(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.frame.errors(state, goal, self.scale)

    @torch.no_grad()
    def set_stats(self, state: torch.Tensor, action: torch.Tensor, after: torch.Tensor) -> None:
        """Standardise inputs and outputs with these (M, S), (M, A), (M, S) transitions (a dataset's)."""
        x, y = self.frame.inputs(state, action), self.frame.targets(state, action, after)
        self.in_mean.copy_(x.mean(0))
        self.in_std.copy_(x.std(0).clamp(min=1e-6))
        self.out_std.copy_(y.std(0).clamp(min=1e-6))
        self.scale.copy_(state.std(0).clamp(min=1e-6))
