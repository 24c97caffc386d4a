"""Shared pytest fixtures.

``shared_data`` is ``../shared/data`` beside the repository (real maps and logs, never copied into
the repository); tests that need it skip with a clear reason when it is absent.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"

cv2.setNumThreads(1)


def shared_path(*parts: str) -> Path:
    """Path under ../shared/data, or skip the calling test with the reason it is missing."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p} is absent (../shared/data beside the repository)")
    return p


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The ../shared/data folder; skips the test when it is absent."""
    return shared_path()
