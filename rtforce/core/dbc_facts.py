"""The DBC facts of :mod:`bus.frames`, kept beside the compile cache: a warm start needs no cantools.

:mod:`bus.frames` loads ``bus/rtforce.dbc`` with cantools, whose import (python-can with it) costs
about 0.1 s of CPU: a tenth of a warm ``rtforce simulate``. Here every signal's facts (scale,
range, unit, value table) are written, on first use, to one JSON file in the compile cache's
folder (:func:`rtforce.core.jit.cache_folder`), named by the sha256 of the DBC, of bus/frames.py,
of bus/signal_facts.py and of this module: an edit of any of them reads the DBC afresh. With the
cache off, or a file that cannot be read or written, :mod:`bus.frames` answers. A signal the file
does not hold (one without a range, or without a value table) is asked of :mod:`bus.frames`,
which raises its error.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.util
import json
from pathlib import Path
from typing import Any

from bus.signal_facts import SignalFacts
from rtforce.core.jit import cache_folder, write_atomically

__all__ = ["SignalFacts", "signal_facts", "value_names"]

_FORMAT = 1


def signal_facts(message_name: str, signal_name: str) -> SignalFacts:
    """``bus.frames.signal_facts``: scale, DBC minimum/maximum and unit of one signal."""
    facts = _facts()["signals"].get(f"{message_name}.{signal_name}")
    if facts is None:
        from bus import frames

        return frames.signal_facts(message_name, signal_name)
    return SignalFacts(*facts)


def value_names(message_name: str, signal_name: str) -> tuple[str, ...]:
    """``bus.frames.value_names``: an enumerated signal's names indexed by raw value 0, 1, 2, ..."""
    names = _facts()["value_names"].get(f"{message_name}.{signal_name}")
    if names is None:
        from bus import frames

        return frames.value_names(message_name, signal_name)
    return tuple(names)


@functools.cache
def _facts() -> dict[str, Any]:
    """Every signal's facts: from the file when it is there and current, else from the DBC."""
    sources = _source_files()
    digest = _digest(sources) if sources is not None else None
    folder = cache_folder() if digest is not None else None
    if folder is None:
        return _read_dbc()
    path = folder / f"dbc-facts-{digest}.json"
    try:
        stored = json.loads(path.read_text(encoding="utf-8"))
        if stored.get("format") == _FORMAT:
            return stored
    except (OSError, ValueError):
        pass
    facts = _read_dbc()
    write_atomically(path, json.dumps(facts))
    return facts


def _read_dbc() -> dict[str, Any]:
    """The facts of every signal of bus/rtforce.dbc, as bus.frames gives them (cantools)."""
    from bus import frames
    from bus.errors import DbcError

    signals: dict[str, list[Any]] = {}
    names: dict[str, list[str]] = {}
    for message in frames.load_dbc(frames.DEFAULT_DBC).messages:
        for signal in message.signals:
            key = f"{message.name}.{signal.name}"
            try:
                facts = frames.signal_facts(message.name, signal.name)
                signals[key] = [facts.scale, facts.minimum, facts.maximum, facts.unit]
            except DbcError:
                pass  # no range: bus.frames raises its error when asked
            with contextlib.suppress(DbcError):  # no value table
                names[key] = list(frames.value_names(message.name, signal.name))
    return {"format": _FORMAT, "signals": signals, "value_names": names}


def _source_files() -> tuple[Path, ...] | None:
    """The DBC, bus/frames.py, bus/signal_facts.py and this module, found without importing
    bus.frames (cantools)."""
    spec = importlib.util.find_spec("bus.frames")
    if spec is None or not spec.origin:
        return None
    frames_file = Path(spec.origin)
    dbc = frames_file.with_name("rtforce.dbc")  # bus.frames.DEFAULT_DBC
    return (dbc, frames_file, frames_file.with_name("signal_facts.py"), Path(__file__))


def _digest(paths: tuple[Path, ...]) -> str | None:
    """sha256 of the files' bytes, or None when one cannot be read."""
    digest = hashlib.sha256()
    try:
        for path in paths:
            digest.update(path.read_bytes() + b"\0")
    except OSError:
        return None
    return digest.hexdigest()[:32]
