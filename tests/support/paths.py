"""Test helper: the repository's folders, for tests that read its files (docs, docker/, recorded vectors)."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data"  # recorded inputs (tools/lava_vectors.py writes data/lava/vectors.json)
