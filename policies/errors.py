"""Errors of the policies package that callers catch (kept free of heavy imports)."""

from __future__ import annotations


class PolicyLoadError(ValueError):
    """A checkpoint that cannot be used, with the reason."""
