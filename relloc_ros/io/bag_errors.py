"""Errors of the bag reader and writer: one root, :class:`BagError`, and its kinds."""

from __future__ import annotations

from relloc_ros.core.errors import RellocError

__all__ = [
    "BagError",
    "BagFormatError",
    "BagTopicError",
    "BagTypeError",
]


class BagError(RellocError):
    """A bag that cannot be used (base class)."""

class BagFormatError(BagError):
    """A missing, truncated or corrupt bag."""

class BagTopicError(BagError):
    """A required topic is missing from a bag."""

class BagTypeError(BagError):
    """A topic carries a message type other than the contract's."""
