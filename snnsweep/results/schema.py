"""The results schema (SQLAlchemy 2 typed ORM). Every table is prefixed `snn_`.

Optuna's RDB storage shares the database file and owns un-prefixed names (`studies`, `trials`,
`version_info`, ...); our metadata only ever creates or inspects the tables declared here.
Bump SCHEMA_VERSION with every change to these tables; a database written by a newer version
is refused (see engine.check_schema).
"""
from __future__ import annotations

import datetime as dt
import json
import sys
from typing import Any

from sqlalchemy import JSON, Boolean, DateTime, Float, ForeignKey, Index, Integer, String, Text, UniqueConstraint, event
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

SCHEMA_VERSION = 1
TRIAL_STATUSES = ("pending", "running", "completed", "failed", "pruned")  # pruned: Optuna searches only
SWEEP_STATUSES = ("pending", "running", "interrupted", "completed", "failed")


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC).replace(tzinfo=None)


class Base(DeclarativeBase):
    pass


class Meta(Base):
    """Key/value facts about the database itself (schema_version)."""

    __tablename__ = "snn_meta"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class Sweep(Base):
    __tablename__ = "snn_sweeps"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    kind: Mapped[str] = mapped_column(String(16))  # grid | td3 | optuna
    algorithm: Mapped[str] = mapped_column(String(16))
    preset: Mapped[str] = mapped_column(String(32), default="")
    spec_path: Mapped[str] = mapped_column(Text, default="")
    spec_toml: Mapped[str] = mapped_column(Text)  # the file as read
    spec_json: Mapped[dict[str, Any]] = mapped_column(JSON)  # the resolved spec (preset applied)
    spec_hash: Mapped[str] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16), default="pending")
    n_trials: Mapped[int] = mapped_column(Integer, default=0)
    version: Mapped[str] = mapped_column(String(32))  # snnsweep version that created the sweep
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime)
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime)
    # the driver currently working on the sweep (a second driver is refused while it lives)
    driver_host: Mapped[str | None] = mapped_column(String(255))
    driver_pid: Mapped[int | None] = mapped_column(Integer)
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(DateTime)

    trials: Mapped[list[Trial]] = relationship(back_populates="sweep", cascade="all, delete-orphan")


class Trial(Base):
    __tablename__ = "snn_trials"
    __table_args__ = (
        UniqueConstraint("sweep_id", "key", name="uq_snn_trials_sweep_key"),
        Index("ix_snn_trials_sweep_status", "sweep_id", "status"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)  # the trial id users see
    sweep_id: Mapped[int] = mapped_column(ForeignKey("snn_sweeps.id", ondelete="CASCADE"))
    index: Mapped[int] = mapped_column(Integer)  # position in the expanded grid
    key: Mapped[str] = mapped_column(String(255))  # canonical parameters: identity within the sweep
    population: Mapped[str] = mapped_column(String(255))  # shape group the trial trains in
    # parameters
    algorithm: Mapped[str] = mapped_column(String(16))
    env_id: Mapped[str] = mapped_column(String(64))
    variant: Mapped[str] = mapped_column(String(32))
    network: Mapped[str] = mapped_column(String(8))  # snn | ann
    alpha: Mapped[float | None] = mapped_column(Float)
    beta: Mapped[float | None] = mapped_column(Float)
    threshold: Mapped[float | None] = mapped_column(Float)
    sigma: Mapped[float | None] = mapped_column(Float)
    sim_time: Mapped[int | None] = mapped_column(Integer)
    encoding: Mapped[str | None] = mapped_column(String(16))
    timing: Mapped[str | None] = mapped_column(String(16))
    seed: Mapped[int] = mapped_column(Integer)
    budget: Mapped[int] = mapped_column(Integer)
    budget_unit: Mapped[str] = mapped_column(String(16))  # episodes | steps
    settings: Mapped[dict[str, Any]] = mapped_column(JSON)  # agent settings; its grid point (sim_time, ...) is in the columns
    # outcome
    status: Mapped[str] = mapped_column(String(16), default="pending")
    error: Mapped[str | None] = mapped_column(Text)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    host: Mapped[str | None] = mapped_column(String(255))
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime)
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime)
    wall_time_s: Mapped[float | None] = mapped_column(Float)
    env_steps: Mapped[int | None] = mapped_column(Integer)
    returns: Mapped[list[float] | None] = mapped_column(JSON)  # the learning curve: return per episode
    metric: Mapped[float | None] = mapped_column(Float)  # DQN: max 100-episode training average; TD3: final eval mean
    solved: Mapped[bool | None] = mapped_column(Boolean)
    episodes_to_solve: Mapped[int | None] = mapped_column(Integer)
    firing_rates: Mapped[list[float] | None] = mapped_column(JSON)  # per hidden layer
    firing_rate_l1: Mapped[float | None] = mapped_column(Float)
    firing_rate_l2: Mapped[float | None] = mapped_column(Float)
    extra: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    checkpoint_path: Mapped[str | None] = mapped_column(Text)
    checkpoint_sha256: Mapped[str | None] = mapped_column(String(64))

    sweep: Mapped[Sweep] = relationship(back_populates="trials")


class Artifact(Base):
    """Extra files a member produced (e.g. a spike raster), written by the driver beside the checkpoint."""

    __tablename__ = "snn_artifacts"
    __table_args__ = (UniqueConstraint("trial_id", "name", name="uq_snn_artifacts_trial_name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("snn_trials.id", ondelete="CASCADE"))
    name: Mapped[str] = mapped_column(String(255))
    path: Mapped[str] = mapped_column(Text)
    sha256: Mapped[str] = mapped_column(String(64))


class EmulatorScore(Base):
    """The fixed-point emulator's closed-loop score of one trained spiking member (snnsweep.emulator)."""

    __tablename__ = "snn_emulator_scores"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("snn_trials.id", ondelete="CASCADE"), unique=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    episodes: Mapped[int | None] = mapped_column(Integer)
    retention: Mapped[float | None] = mapped_column(Float)  # emulated / float return, when reported
    error: Mapped[str | None] = mapped_column(Text)  # scoring failed: why (the trial itself stays completed)
    scores: Mapped[dict[str, Any]] = mapped_column(JSON)  # score_checkpoint's dict as returned


SNN_TABLES = [t for t in Base.metadata.sorted_tables]
# Optuna's RDB storage (optuna.storages._rdb.models, and its Alembic version table): a database holding
# these and ours, or only these, is one we may share; any other table makes it another program's
OPTUNA_TABLES = frozenset({
    "studies", "study_directions", "study_user_attributes", "study_system_attributes", "trials",
    "trial_user_attributes", "trial_system_attributes", "trial_params", "trial_values", "trial_intermediate_values",
    "trial_heartbeats", "version_info", "alembic_version"})


class MalformedJSON(dict):
    """A JSON column whose stored text does not parse (written by hand or another program): empty and falsy,
    so every reader sees no value and reads on; a warning names the row and the column once."""

    def __init__(self, text: str, error: str) -> None:
        super().__init__()
        self.text, self.error = text, error


def loads_stored_json(text: str) -> Any:
    """The engines' JSON deserializer: json.loads, or MalformedJSON instead of a JSONDecodeError traceback."""
    try:
        return json.loads(text)
    except ValueError as exc:
        return MalformedJSON(text, str(exc))


_JSON_COLUMNS = {  # model -> (how a warning names its row, its JSON columns)
    Sweep: (lambda r: f"sweep {r.name}", ("spec_json",)),
    Trial: (lambda r: f"trial {r.id}", ("settings", "returns", "firing_rates", "extra")),
    EmulatorScore: (lambda r: f"the emulator score of trial {r.trial_id}", ("scores",)),
}
_warned: set[tuple[str, str]] = set()


def _warn_malformed(row: Base, _context: object) -> None:
    name, columns = _JSON_COLUMNS[type(row)]
    for col in columns:
        value = row.__dict__.get(col)
        if isinstance(value, MalformedJSON) and (name(row), col) not in _warned:
            _warned.add((name(row), col))
            print(f"warning: {name(row)}: its {col} column holds malformed JSON ({value.error}); read as empty",
                  file=sys.stderr)


for _model in _JSON_COLUMNS:
    event.listen(_model, "load", _warn_malformed)
