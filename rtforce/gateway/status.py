"""The status file: one JSON object, replaced atomically, so a reader never sees half of one.

Written to ``NAME.tmp`` in the same folder, then ``os.replace``d over ``NAME`` (atomic on POSIX
within one file system). Not fsync'ed: it is rewritten every second, and /run is a tmpfs.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["write_status"]


def write_status(path: str | Path, payload: dict[str, Any]) -> None:
    path = Path(path)
    text = json.dumps(payload, indent=2, allow_nan=False, default=str) + "\n"
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8") as handle:
        handle.write(text)
    os.replace(tmp, path)
