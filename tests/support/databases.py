"""Test helper: read a results database from outside the process that writes it."""
from __future__ import annotations

import sqlite3
from pathlib import Path


def trial_statuses(db: Path) -> dict[str, int]:
    """status -> number of trials in SQLite file `db`, read-only; {} before the driver made the file or tables."""
    if not db.exists():
        return {}
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
    try:
        return dict(con.execute("SELECT status, count(*) FROM snn_trials GROUP BY status").fetchall())
    except sqlite3.OperationalError:
        return {}
    finally:
        con.close()
