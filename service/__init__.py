"""The CAPE HTTP planning service (docs/design.md §7): `create_app(Settings())`, or `cape serve`."""

from service.app import create_app
from service.settings import Settings

__all__ = ["Settings", "create_app"]
