"""File-name-safe names for policy specs (a cached episode's name starts with its policy's)."""

from __future__ import annotations

import re


def slug(spec: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", spec)
