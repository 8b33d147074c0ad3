"""rtforce.core.files.replace_atomically: the one way a file's content is replaced."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from rtforce.core.files import replace_atomically


def test_the_content_is_replaced_and_no_temporary_file_stays(tmp_path: Path) -> None:
    path = tmp_path / "report.json"
    path.write_text("old")
    replace_atomically(path, "new ✓")
    assert path.read_text(encoding="utf-8") == "new ✓"
    replace_atomically(path, "durable", durable=True)
    assert path.read_text() == "durable"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


def test_the_new_file_has_the_usual_mode_not_a_private_one(tmp_path: Path) -> None:
    previous = os.umask(0o022)
    try:
        replace_atomically(tmp_path / "status.json", "{}")
    finally:
        os.umask(previous)
    assert (tmp_path / "status.json").stat().st_mode & 0o777 == 0o644


def test_a_failed_write_raises_and_leaves_the_old_content_and_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "memory.json"
    path.write_text("old")
    with pytest.raises(UnicodeEncodeError):
        replace_atomically(path, "\udcff")  # a lone surrogate: not encodable as UTF-8
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["memory.json"]
    with pytest.raises(OSError):
        replace_atomically(tmp_path / "no-such-folder" / "x.json", "text")


def test_readers_see_one_whole_content_while_writers_race(tmp_path: Path) -> None:
    path = tmp_path / "shared.json"
    contents = [str(i) * 20_000 for i in range(4)]
    replace_atomically(path, contents[0])
    torn: list[int] = []
    stop = threading.Event()

    def write(text: str) -> None:
        while not stop.is_set():
            replace_atomically(path, text)

    writers = [threading.Thread(target=write, args=(text,)) for text in contents]
    for writer in writers:
        writer.start()
    try:
        for _ in range(300):
            seen = path.read_text()
            if seen not in contents:
                torn.append(len(seen))
    finally:
        stop.set()
        for writer in writers:
            writer.join()
    assert torn == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared.json"]
