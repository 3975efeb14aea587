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


@pytest.fixture(params=[0, 8], ids=["anchored", "direct"])
def both_distance_searches(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> int:
    """The batch's closest points on a polyline searched both ways: always by the anchored search (0),
    and one segment at a time wherever a run of rows (of any number) has at most 8 segments in its
    windows (as the default does for a run of 1500 rows or more)."""
    import service.tracking.batch

    monkeypatch.setattr(service.tracking.batch, "_DIRECT_SEGMENTS", request.param)
    monkeypatch.setattr(service.tracking.batch, "_DIRECT_MIN_ROWS", 0)
    return int(request.param)
