"""The status file: one JSON object, replaced atomically, so a reader never sees half of one.

Written by :func:`rtforce.core.files.replace_atomically` (a temporary file in the same folder,
renamed over ``NAME``). Not fsync'ed: it is rewritten every second, and /run is a tmpfs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rtforce.core.files import replace_atomically

__all__ = ["write_status"]


def write_status(path: str | Path, payload: dict[str, Any]) -> None:
    path = Path(path)
    text = json.dumps(payload, indent=2, allow_nan=False, default=str) + "\n"
    replace_atomically(path, text)
