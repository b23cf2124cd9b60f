"""The package version (one place; read by setup and the kernel cache)."""

__version__ = "0.1.0"
