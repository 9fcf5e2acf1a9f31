"""Exceptions raised by the library; each message says what is wrong, where, and how to fix it.

The service maps `CapeInputError` subclasses to 4xx answers using their `field`.
"""

from __future__ import annotations


class CapeError(Exception):
    """Base class of every error CAPE raises on purpose."""


class CapeInputError(CapeError, ValueError):
    """A caller passed a value CAPE cannot use (wrong shape, dtype, range, NaN...)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class CheckpointError(CapeError):
    """A checkpoint file is missing, truncated, corrupt, of another format version, or mismatched."""


class DatasetError(CapeError):
    """A dataset file is missing, truncated or inconsistent."""


class EncoderWeightsMissingError(CapeError, FileNotFoundError):
    """Pretrained encoder weights are not available locally."""
