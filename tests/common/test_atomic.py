from __future__ import annotations

from pathlib import Path

from common.atomic import create_once
from common.workers import process_pool


def _create(final: Path, text: str) -> bool:
    return create_once(final, text)


def test_of_processes_racing_to_create_a_file_exactly_one_writes_it(tmp_path):
    final = tmp_path / "made" / "once.json"
    with process_pool(4) as pool:
        written = list(pool.map(_create, [final] * 8, [f"writer {k}" for k in range(8)]))
    assert written.count(True) == 1
    assert final.read_text() == f"writer {written.index(True)}"
    assert sorted(p.name for p in final.parent.iterdir()) == ["once.json"]  # no temporary left
