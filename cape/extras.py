"""Optional dependencies (pyproject.toml's extras): which modules each extra brings, and the one-line error
that names the extra to install when one of them is missing.

Commands check their extras before they start (`require_extras`, in the parent process: a worker pool would
otherwise print one traceback per worker); an import that fails later, e.g. transformers for a checkpoint
with a DINOv2 encoder, is mapped to the same error by `missing_extra`.
"""

from __future__ import annotations

import importlib.util

from cape.errors import CapeError

# Top-level modules each extra provides, its packages' own dependencies included (gym-pusht imports pygame,
# pymunk, shapely and cv2): a broken partial install then names the extra too. Keys: pyproject.toml's extras.
EXTRAS: dict[str, tuple[str, ...]] = {
    "sim": ("gym_pusht", "gymnasium", "pymunk", "pygame", "shapely", "cv2", "imageio"),
    "data": ("pyarrow", "av"),
    "arm": ("metaworld", "mujoco", "gymnasium", "scipy", "packaging"),
    "dinov2": ("transformers",),
    # cape bench engines: OpenVINO, ONNX Runtime and torch.onnx.export's dependencies (onnx, onnxscript)
    "engines": ("openvino", "onnxruntime", "onnx", "onnxscript"),
    # python-multipart is left out: its module was renamed (multipart -> python_multipart) across versions
    "serve": ("fastapi", "uvicorn", "pydantic_settings", "prometheus_client"),
}


class MissingExtraError(CapeError, ImportError):
    """A command needs an optional extra that is not installed; the message says how to install it."""

    def __init__(self, extra: str, module: str) -> None:
        super().__init__(f"this needs the `{extra}` extra (module {module!r} is not installed): install it with "
                         f"`scripts/setup {extra}` or `pip install -e '.[{extra}]'`")
        self.extra, self.module = extra, module


def _importable(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a finder that refuses it, or a module half torn down
        return False


def require_extras(*extras: str) -> None:
    """Raise `MissingExtraError` for the first module of `extras` that cannot be imported (without importing it)."""
    for extra in extras:
        for module in EXTRAS[extra]:
            if not _importable(module):
                raise MissingExtraError(extra, module)


def missing_extra(exc: ImportError) -> MissingExtraError | None:
    """The extra behind a `ModuleNotFoundError` of one of its modules (e.g. from a worker), else None."""
    name = (getattr(exc, "name", None) or "").split(".")[0]
    for extra, modules in EXTRAS.items():
        if name in modules:
            return MissingExtraError(extra, name)
    return None
