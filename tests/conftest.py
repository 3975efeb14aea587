"""Fixtures shared by several test files."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest


def _mount_tmpfs(target: Path, options: str) -> bool:
    target.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(target)],
                            capture_output=True, check=False)
    return result.returncode == 0


@pytest.fixture
def mount_tmpfs(tmp_path: Path) -> Iterator[Callable[[str], Path]]:
    """Mount a small or read-only tmpfs (a real full disk, a real EROFS); root only.
    As root, permission bits do not make a directory unwritable: a mount does."""
    mounted: list[Path] = []

    def mount(options: str) -> Path:
        target = tmp_path / f"mnt{len(mounted)}"
        if os.geteuid() != 0 or not _mount_tmpfs(target, options):
            pytest.skip("cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN)")
        mounted.append(target)
        return target

    yield mount
    for target in reversed(mounted):
        subprocess.run(["umount", "-l", str(target)], capture_output=True, check=False)


@pytest.fixture(params=[(0, 0), (8, 0), (8, 1 << 62)], ids=["anchored", "direct", "gathered"])
def each_distance_search(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> int:
    """The batch's closest points on a polyline searched each way it can be: always by the anchored
    search; one segment at a time for every run of rows (of any number) with at most 8 segments in
    its windows (as the default does for a run of 1500 rows or more); each row's own few segments
    gathered (as the default does for the rows of smaller runs)."""
    import service.tracking.batch

    segments, min_rows = request.param
    monkeypatch.setattr(service.tracking.batch, "_DIRECT_SEGMENTS", segments)
    monkeypatch.setattr(service.tracking.batch, "_DIRECT_MIN_ROWS", min_rows)
    return int(segments)
