"""The correction log: every tick the loop runs, in one SQLite database per run directory.

    RUN/log.sqlite              runs, episodes, ticks, human_actions, control_chunks
                                (schema_version says which layout)
    RUN/frames/<episode>/<tick>.png

SQLite in WAL mode with `synchronous=NORMAL`: each tick is its own committed transaction, so a
run killed at any point (even SIGKILL) loses at most the tick in flight, and the database opens
cleanly afterwards. Frames are written before their row, so a row never points at a missing
file. Readers (`phoenix log show`) can open the database while a run writes it.
"""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

SCHEMA_VERSION = 2  # 2: human_actions and control_chunks joined the schema, ticks.late (realtime clock)
SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY, started REAL NOT NULL, config TEXT NOT NULL, servers TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS episodes (
    id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id), task TEXT NOT NULL, variant TEXT,
    seed INTEGER NOT NULL, method TEXT NOT NULL, started REAL NOT NULL, ended REAL,
    success INTEGER, steps INTEGER, reason TEXT, end_phase TEXT
);
CREATE TABLE IF NOT EXISTS ticks (
    id INTEGER PRIMARY KEY, episode_id INTEGER NOT NULL REFERENCES episodes(id), tick INTEGER NOT NULL,
    step INTEGER NOT NULL, proposal INTEGER NOT NULL, decided INTEGER NOT NULL, decided_by TEXT NOT NULL,
    failure INTEGER NOT NULL, failure_type TEXT, reflection TEXT, goal TEXT, disagreement TEXT, phase TEXT,
    corrector_error TEXT, latency TEXT NOT NULL, frame TEXT, success_so_far INTEGER NOT NULL, time REAL NOT NULL,
    late INTEGER, UNIQUE (episode_id, tick)
);
-- The operator console's actions (orchestrator/human_console.py), with who took them.
CREATE TABLE IF NOT EXISTS human_actions (
    id INTEGER PRIMARY KEY, episode_id INTEGER NOT NULL, tick INTEGER NOT NULL, operator TEXT NOT NULL,
    action TEXT NOT NULL, instruction INTEGER, failure_type TEXT, reflection TEXT, goal TEXT, advice TEXT,
    time REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS human_actions_episode ON human_actions (episode_id, tick);
-- Chunks sent to external robot controllers (orchestrator/control.py): as proposed, as sent.
CREATE TABLE IF NOT EXISTS control_chunks (
    episode_id INTEGER NOT NULL, tick INTEGER NOT NULL, clipped INTEGER NOT NULL, proposed TEXT NOT NULL,
    sent TEXT NOT NULL, deadline REAL NOT NULL, PRIMARY KEY (episode_id, tick)
);
"""
# From version -> the columns (table, column, type) it lacks; new tables come from SCHEMA itself.
MIGRATIONS = {1: [("ticks", "late", "INTEGER")]}


class LogError(ValueError):
    """A log that cannot be opened or read; the message names the file."""


@dataclass
class TickRow:
    tick: int
    step: int
    proposal: int
    decided: int
    decided_by: str  # instructor | corrector | human
    failure: bool
    failure_type: str | None
    reflection: str | None
    goal: str | None
    disagreement: str | None
    phase: str | None
    corrector_error: str | None
    latency: dict  # server -> ms
    frame: str | None
    success_so_far: bool
    late: bool | None = None  # realtime clock only


class CorrectionLog:
    def __init__(self, run_dir: Path) -> None:
        self.root = Path(run_dir)
        self.root.mkdir(parents=True, exist_ok=True)
        self.path = self.root / "log.sqlite"
        try:
            # Autocommit (each statement its own transaction); callers that write from several
            # threads serialise their calls (orchestrator/table_eval.py holds a lock).
            self.db = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            self.db.executescript(SCHEMA)
            found = self.db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        except sqlite3.DatabaseError as exc:
            raise LogError(f"{self.path}: not a correction log ({exc})") from None
        if found is None:
            self.db.execute("INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        elif int(found[0]) in MIGRATIONS:
            self._migrate(int(found[0]))
        elif int(found[0]) != SCHEMA_VERSION:
            raise LogError(f"{self.path}: schema version {found[0]}, this reader knows {SCHEMA_VERSION}")

    def _migrate(self, version: int) -> None:
        """An older log, upgraded in one transaction (a crash leaves it at its old version)."""
        self.db.execute("BEGIN IMMEDIATE")
        try:
            for table, column, kind in MIGRATIONS[version]:
                # A table SCHEMA has just created already has the column.
                if column not in {row[1] for row in self.db.execute(f"PRAGMA table_info({table})")}:
                    self.db.execute(f"ALTER TABLE {table} ADD COLUMN {column} {kind}")
            self.db.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(SCHEMA_VERSION),))
            self.db.execute("COMMIT")
        except sqlite3.DatabaseError as exc:
            self.db.execute("ROLLBACK")
            raise LogError(f"{self.path}: could not upgrade schema version {version} ({exc})") from None

    def close(self) -> None:
        self.db.close()

    def meta_value(self, key: str) -> str | None:
        found = self.db.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
        return None if found is None else found[0]

    def set_meta_value(self, key: str, value: str) -> None:
        self.db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))

    def absorb(self, other: Path, frames_under: str) -> int:
        """Copy another run directory's log into this one, in one transaction: its runs, episodes
        and their rows under new ids, its frame paths rewritten to `frames_under`/their path (the
        other directory as seen from this one; the frames stay where they are). Returns the
        episodes copied. `eval policy --workers` merges its parts' logs this way."""
        source = CorrectionLog(other)  # opens (and upgrades) it first: the same schema as this one
        source.close()
        offsets = {t: self.db.execute(f"SELECT COALESCE(MAX(id), 0) FROM {t}").fetchone()[0] for t in ("runs", "episodes")}
        remap = {"run_id": f"run_id + {offsets['runs']}", "episode_id": f"episode_id + {offsets['episodes']}",
                 "frame": "CASE WHEN frame IS NULL THEN NULL ELSE ? || '/' || frame END"}
        self.db.execute("ATTACH DATABASE ? AS other", (str(Path(other) / "log.sqlite"),))
        try:
            self.db.execute("BEGIN IMMEDIATE")
            try:
                for table in ("runs", "episodes", "ticks", "human_actions", "control_chunks"):
                    columns = [row[1] for row in self.db.execute(f"PRAGMA table_info({table})")]
                    if table in offsets:  # their own ids move past this log's
                        expressions = [f"id + {offsets[table]}" if c == "id" else remap.get(c, c) for c in columns]
                    else:  # rows keyed by their episode: new ids of their own
                        columns = [c for c in columns if c != "id"]
                        expressions = [remap.get(c, c) for c in columns]
                    args = (frames_under,) if "frame" in columns else ()
                    self.db.execute(f"INSERT INTO main.{table} ({', '.join(columns)}) "
                                    f"SELECT {', '.join(expressions)} FROM other.{table}", args)
                copied = self.db.execute("SELECT COUNT(*) FROM other.episodes").fetchone()[0]
                self.db.execute("COMMIT")
            except sqlite3.DatabaseError as exc:
                self.db.execute("ROLLBACK")
                raise LogError(f"{self.path}: could not copy {other}/log.sqlite ({exc})") from None
        finally:
            self.db.execute("DETACH DATABASE other")
        return int(copied)

    def start_run(self, config: dict, servers: dict) -> int:
        """`servers`: name -> its /v1/info (checkpoint ids, vocabulary hashes, which MPM an MCM learned from)."""
        cur = self.db.execute("INSERT INTO runs (started, config, servers) VALUES (?, ?, ?)",
                              (time.time(), json.dumps(config, default=str), json.dumps(servers, default=str)))
        return int(cur.lastrowid)

    def start_episode(self, run_id: int, task: str, seed: int, method: str, variant: str | None = None) -> int:
        cur = self.db.execute("INSERT INTO episodes (run_id, task, variant, seed, method, started) VALUES (?, ?, ?, ?, ?, ?)",
                              (run_id, task, variant, seed, method, time.time()))
        return int(cur.lastrowid)

    def save_frame(self, episode_id: int, tick: int, image) -> str:
        from PIL import Image

        rel = f"frames/{episode_id}/{tick:05d}.png"
        (self.root / rel).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(image).save(self.root / rel, compress_level=1)
        return rel

    def log_tick(self, episode_id: int, row: TickRow) -> None:
        self.db.execute(
            "INSERT INTO ticks (episode_id, tick, step, proposal, decided, decided_by, failure, failure_type, reflection, "
            "goal, disagreement, phase, corrector_error, latency, frame, success_so_far, time, late) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (episode_id, row.tick, row.step, row.proposal, row.decided, row.decided_by, int(row.failure), row.failure_type,
             row.reflection, row.goal, row.disagreement, row.phase, row.corrector_error, json.dumps(row.latency),
             row.frame, int(row.success_so_far), time.time(), None if row.late is None else int(row.late)),
        )

    def end_episode(self, episode_id: int, success: bool, steps: int, reason: str, end_phase: str | None = None) -> None:
        self.db.execute("UPDATE episodes SET ended=?, success=?, steps=?, reason=?, end_phase=? WHERE id=?",
                        (time.time(), int(success), steps, reason, end_phase, episode_id))

    # -- reading --------------------------------------------------------------------------------
    def episodes(self) -> list[dict]:
        cur = self.db.execute("SELECT * FROM episodes ORDER BY id")
        names = [d[0] for d in cur.description]
        return [dict(zip(names, row)) for row in cur.fetchall()]

    def ticks(self, episode_id: int | None = None) -> list[dict]:
        query, args = "SELECT * FROM ticks", ()
        if episode_id is not None:
            query, args = query + " WHERE episode_id=?", (episode_id,)
        cur = self.db.execute(query + " ORDER BY episode_id, tick", args)
        names = [d[0] for d in cur.description]
        return [{**dict(zip(names, row)), "latency": json.loads(row[names.index("latency")])} for row in cur.fetchall()]

    def runs(self) -> list[dict]:
        cur = self.db.execute("SELECT * FROM runs ORDER BY id")
        return [{"id": r[0], "started": r[1], "config": json.loads(r[2]), "servers": json.loads(r[3])} for r in cur.fetchall()]


def open_log(run_dir: Path) -> CorrectionLog:
    """An existing run's log (never creates one: a typo must not make an empty log)."""
    if not (Path(run_dir) / "log.sqlite").is_file():
        raise LogError(f"{run_dir}: no log.sqlite (not a run directory)")
    return CorrectionLog(run_dir)


class TickLogger:
    """The loop's `on_tick` callback: each tick a committed row (and its frame)."""

    def __init__(self, log: CorrectionLog, episode_id: int, camera: str, frames: bool = True, decided_by: str = "corrector",
                 realtime: bool = False):
        self.log, self.episode_id, self.camera, self.frames, self.decided_by = log, episode_id, camera, frames, decided_by
        self.realtime = realtime  # the realtime clock marks late ticks; stepped ticks are never late

    def __call__(self, tick) -> None:
        c = tick.correction
        frame = None
        if self.frames and tick.frame is not None:
            frame = self.log.save_frame(self.episode_id, tick.tick, tick.frame.images[self.camera])
        by = self.decided_by if c is not None and c.failure else "instructor"
        self.log.log_tick(self.episode_id, TickRow(
            tick=tick.tick, step=tick.step, proposal=tick.proposal, decided=tick.decided, decided_by=by,
            failure=bool(c and c.failure), failure_type=c.failure_type if c else None,
            reflection=c.reflection if c else None, goal=c.goal if c else None, disagreement=c.disagreement if c else None,
            phase=c.phase if c else None, corrector_error=c.error if c else None,
            latency={k: round(v, 2) for k, v in tick.latency.items()}, frame=frame, success_so_far=tick.success,
            late=tick.late if self.realtime else None,
        ))
