"""Files that a reader never sees half-written: the one way rtforce replaces a file's content.

The text goes to a temporary file of its own in the same folder (named for the writing process and a
random suffix, so processes that write the same file at once never share one), which is then renamed
over the file (``os.replace``: atomic on POSIX within one file system). A reader opens the old content
or the new, never part of either. The temporary file is created with the process's usual mode (its
umask applies, as for any file it writes), and none is left behind when the write fails.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path

__all__ = ["replace_atomically"]


def replace_atomically(path: str | Path, text: str, *, durable: bool = False) -> None:
    """Replace ``path``'s content with ``text`` (UTF-8) atomically; ``durable``: also fsync it
    before the rename, so that the new content survives a power cut. Raises OSError."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with temporary.open("x", encoding="utf-8") as handle:
            handle.write(text)
            if durable:
                handle.flush()
                os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(OSError):
            temporary.unlink()
        raise
