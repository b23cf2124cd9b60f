"""The package's root exception: every error relloc_ros raises on purpose is a :class:`RellocError`.

Each concern has its own kind beneath it (``WindowError``, ``BagError``, ``SdpError``, ...), and most also
derive from the built-in they refine (``ValueError`` for bad input, ``RuntimeError`` for a solver that
fails), so ``except ValueError`` keeps working; ``except RellocError`` catches them all.
"""

from __future__ import annotations

__all__ = ["RellocError"]


class RellocError(Exception):
    """Root of the package's exceptions."""
