"""The place database: one crash-safe on-disk store of keyframes (latent, descriptor, canonicalization).

Storage choice: SQLite (stdlib) in WAL mode with ``synchronous=FULL`` and one transaction per ``add``.
A commit is atomic and is in the write-ahead log (fsynced) before ``add`` returns, so a process killed
at any moment -- SIGKILL included -- reopens with every keyframe whose ``add`` returned and no torn
record; SQLite also gives random access by id without an index file of our own.  SQLite does not
checksum row contents, so every record carries a CRC-32 over all its fields: a record damaged on disk
is reported by id (``CorruptRecordError``, ``verify()``) while every other record stays readable.

Latents are stored quantized to uint8 with one scale/offset per channel (error <= scale / 2) and then
zstd-compressed; the L2-normalized global descriptor is stored as float32 for the FAISS index.

Scale: opening streams the records once (each checksummed, none kept) and mirrors only ids, timestamps and
prior positions in RAM (40 bytes a keyframe, compact arrays); latents and descriptors are read on demand
(``get_many``, ``descriptor_batches``), so a store of 10^6 keyframes (~9 GB) opens in bounded memory.
``add_many`` writes many keyframes in one transaction (one fsync), the way to build a large store.

Derived files: an index built from the store (e.g. the detector's inverted file) can be kept beside it
(``save_derived``: ``<db>.<name>``) with its SHA-256, the number of leading records it covers and the settings
it was built with recorded in the store's metadata; ``derived`` hands it back only when all of these still
hold, so a stale, damaged or foreign file is never parsed and the caller rebuilds it instead.

Notes are small checksummed JSON records by id, written in the keyframe's own transaction or alone: what
``detect`` found for each scan (or why it skipped one), so that an interrupted run resumes where its last
commit left it.  Their table is created by the first note, so stores made before notes existed still open.

One module over 400 lines: ``PlaceDatabase`` is one class over one schema, whose methods share its
transaction, checksum and mirror rules; split, each part would have to know the others' invariants.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import sqlite3
import struct
import warnings
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zstandard

from findernet.errors import CorruptRecordError, DatabaseError
from findernet.geometry import rpy_matrix, se3
from findernet.quantization import dequantize_latent, quantize_latent

FORMAT_NAME = "findernet-place-database"
FORMAT_VERSION = 1
APPLICATION_ID = 0x464E4442  # "FNDB" in the SQLite header, identifies our files before any query
SQLITE_MAGIC = b"SQLite format 3\x00"
ZSTD_LEVEL = 3  # on uint8 latent codes as small as level 9 (+0.3 %) at a quarter of the time

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE keyframes (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,  -- insertion order, 1, 2, ...
    id INTEGER NOT NULL UNIQUE,
    timestamp REAL,
    source TEXT NOT NULL,
    canonical BLOB NOT NULL,    -- float64 roll_deg, pitch_deg, plane a b c d, sensor_height
    pose BLOB,                  -- float64 4 x 4 pose prior, or NULL
    descriptor BLOB NOT NULL,   -- float32 D
    scale BLOB NOT NULL,        -- float32 C, per-channel quantization step
    offset BLOB NOT NULL,       -- float32 C, per-channel minimum
    latent BLOB NOT NULL,       -- zstd(uint8 C x h x w)
    crc INTEGER NOT NULL        -- CRC-32 of all fields above but seq
);
"""
_COLUMNS = "seq, id, timestamp, source, canonical, pose, descriptor, scale, offset, latent, crc"
# created by the first note; crc: CRC-32 of (id, note)
_NOTES_SCHEMA = "CREATE TABLE IF NOT EXISTS notes (id INTEGER PRIMARY KEY, note TEXT NOT NULL, crc INTEGER NOT NULL)"
_RESERVED_META = ("format", "version", "latent_shape", "descriptor_dim")  # kept by the store itself
_DERIVED_META = "derived."  # meta key prefix of a derived file's record (JSON: sha256, bytes, rows, settings)

log = logging.getLogger(__name__)


@dataclass
class PlaceRecord:
    """One place: its latent (C x h x w), global descriptor (D), canonicalization and optional pose prior.

    ``roll_deg``/``pitch_deg``/``plane``/``sensor_height`` are those of ``CanonicalScan``; the plane is
    (a, b, c, d) in the sensor frame.  ``pose_prior`` is a 4 x 4 sensor pose (e.g. from odometry).
    """

    id: int
    latent: np.ndarray
    descriptor: np.ndarray
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    plane: np.ndarray | None = None
    sensor_height: float = 0.0
    timestamp: float | None = None
    pose_prior: np.ndarray | None = None
    source: str = ""

    @property
    def canonical_transform(self) -> np.ndarray:
        """4 x 4 sensor -> canonical transform, rebuilt from roll, pitch and sensor height."""
        rotation = rpy_matrix(math.radians(self.roll_deg), math.radians(self.pitch_deg), 0.0)
        return se3(rotation, [0.0, 0.0, self.sensor_height])

    @property
    def position(self) -> np.ndarray | None:
        return None if self.pose_prior is None else np.asarray(self.pose_prior)[:3, 3]


def _position(pose: bytes | None) -> np.ndarray:
    """Translation of a stored 4 x 4 float64 pose, NaN when the keyframe has no prior."""
    return np.full(3, np.nan) if pose is None else np.frombuffer(pose, dtype=np.float64)[[3, 7, 11]].copy()


class _Column:
    """A growable numpy column (amortised O(1) appends): 10^6 keyframes cost bytes, not Python objects."""

    def __init__(self, dtype, width: tuple = ()):
        self._data = np.empty((16, *width), dtype=dtype)
        self._n = 0

    def extend(self, rows) -> None:
        rows = np.asarray(rows, dtype=self._data.dtype).reshape(-1, *self._data.shape[1:])
        if self._n + len(rows) > len(self._data):
            grown = np.empty((max(2 * len(self._data), self._n + len(rows)), *self._data.shape[1:]), self._data.dtype)
            grown[: self._n] = self._data[: self._n]
            self._data = grown
        self._data[self._n : self._n + len(rows)] = rows
        self._n += len(rows)

    @property
    def values(self) -> np.ndarray:
        """The rows so far, as a read-only view."""
        view = self._data[: self._n]
        view.flags.writeable = False
        return view

    def __len__(self) -> int:
        return self._n


def derived_path(db_path, name: str) -> Path:
    """Where a store's derived file ``name`` lives: beside it, ``<db>.<name>``."""
    return Path(db_path).with_name(f"{Path(db_path).name}.{name}")


def _file_sha256(path: Path, chunk: int = 1 << 22) -> str:
    """Hex SHA-256 of a file, read in chunks (a 10^6-keyframe index is gigabytes)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def _listing(values: list, limit: int = 20) -> str:
    return ", ".join(map(str, values[:limit])) + (" ..." if len(values) > limit else "")


def _record_crc(fields: tuple) -> int:
    """CRC-32 over every stored field of a record, in column order (None hashes as a marker byte)."""
    crc = 0
    for value in fields:
        if value is None:
            chunk = b"\x00<null>"
        elif isinstance(value, bytes):
            chunk = struct.pack("<Q", len(value)) + value
        elif isinstance(value, str):
            chunk = b"s" + value.encode()
        elif isinstance(value, int):
            chunk = struct.pack("<q", value)
        else:
            chunk = struct.pack("<d", value)
        crc = zlib.crc32(chunk, crc)
    return crc


@dataclass(frozen=True)
class VerifyReport:
    """What ``PlaceDatabase.verify`` found: good record count, damaged ids and missing insertion slots."""

    n_good: int
    bad_ids: list
    missing_seqs: list

    @property
    def ok(self) -> bool:
        return not self.bad_ids and not self.missing_seqs


class PlaceDatabase:
    """Keyframes persisted in one SQLite file; ids, timestamps and positions are mirrored in memory, the rest
    is read on demand (one writing process per file: another process's later additions are seen on reopening).

    ``on_corrupt``: ``"raise"`` (default) refuses to open a store with damaged records and names them;
    ``"skip"`` opens it with every intact record, warns, and lists the damaged ones in ``corrupt_ids``.
    """

    def __init__(self, path, create: bool = True, on_corrupt: str = "raise"):
        if on_corrupt not in ("raise", "skip"):
            raise DatabaseError(f"on_corrupt must be 'raise' or 'skip', got {on_corrupt!r}")
        self.path = Path(path)
        self._cctx = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        self._dctx = zstandard.ZstdDecompressor()
        exists = self.path.is_file() and self.path.stat().st_size > 0
        if not exists and not create:
            raise DatabaseError(f"{self.path}: no place database here")
        if exists:
            self._check_header()
        self._conn = sqlite3.connect(self.path, isolation_level=None)
        try:
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=FULL")
            self.meta = self._read_meta() if exists and not self._is_blank() else self._create()
        except sqlite3.DatabaseError as exc:
            self.close()
            raise DatabaseError(f"{self.path}: unreadable place database ({exc})") from exc
        except DatabaseError:
            self.close()
            raise
        self._ids = _Column(np.int64)
        self._positions = _Column(np.float64, (3,))
        self._timestamps = _Column(np.float64)
        self.corrupt_ids: list = []
        self.missing_seqs: list[int] = []
        self._load(on_corrupt)

    # --- opening ---------------------------------------------------------------------------------
    def _check_header(self) -> None:
        with open(self.path, "rb") as f:
            header = f.read(len(SQLITE_MAGIC))
        if header != SQLITE_MAGIC:
            raise DatabaseError(f"{self.path}: not a findernet place database (no SQLite header)")

    def _is_blank(self) -> bool:
        """A SQLite file with no schema and no application id: a creation that was killed before its commit."""
        (tables,) = self._conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
        (application_id,) = self._conn.execute("PRAGMA application_id").fetchone()
        return tables == 0 and application_id == 0

    def _create(self) -> dict:
        """Schema, format header and application id in one transaction: a store exists whole or not at all."""
        meta = {"format": FORMAT_NAME, "version": str(FORMAT_VERSION)}
        self._conn.execute("BEGIN IMMEDIATE")
        self._conn.execute(f"PRAGMA application_id={APPLICATION_ID}")
        for statement in _SCHEMA.split(";"):
            if statement.strip():
                self._conn.execute(statement)
        self._conn.executemany("INSERT INTO meta VALUES (?, ?)", meta.items())
        self._conn.execute("COMMIT")
        return meta

    def _read_meta(self) -> dict:
        (application_id,) = self._conn.execute("PRAGMA application_id").fetchone()
        if application_id != APPLICATION_ID:
            raise DatabaseError(f"{self.path}: a SQLite file but not a findernet place database")
        try:
            meta = dict(self._conn.execute("SELECT key, value FROM meta"))
        except sqlite3.OperationalError as exc:
            raise DatabaseError(f"{self.path}: not a findernet place database ({exc})") from exc
        if meta.get("format") != FORMAT_NAME:
            raise DatabaseError(f"{self.path}: format {meta.get('format')!r}, expected {FORMAT_NAME!r}")
        if meta.get("version") != str(FORMAT_VERSION):
            raise DatabaseError(
                f"{self.path}: place database version {meta.get('version')}, this findernet reads version "
                f"{FORMAT_VERSION}; rebuild it with 'findernet detect --db'"
            )
        return meta

    def _load(self, on_corrupt: str) -> None:
        """Checksum every record and mirror the intact ones' ids, timestamps and positions; damaged or
        unreadable ones are reported, not dropped."""
        report = self._check_rows(self._mirror)
        self.corrupt_ids, self.missing_seqs = report.bad_ids, report.missing_seqs
        if not report.ok:
            message = self._damage_message(report.bad_ids, report.missing_seqs, report.n_good)
            if on_corrupt == "raise":
                raise CorruptRecordError(self.path, report.bad_ids, report.missing_seqs, message)
            warnings.warn(message, stacklevel=3)

    def _damage_message(self, bad: list, missing: list, n_good: int) -> str:
        parts = []
        if bad:
            parts.append(f"damaged record(s) with id {_listing(bad)}")
        if missing:
            parts.append(f"unreadable or lost insertion slot(s) {_listing(missing)}")
        return (
            f"{self.path}: {'; '.join(parts)} (checksum or storage error); {n_good} other keyframes are "
            "intact: open with PlaceDatabase(path, on_corrupt='skip') to use them"
        )

    def _mirror(self, rows: list) -> None:
        """Append intact rows (seq, id, timestamp, source, canonical, pose, ...) to the in-memory columns."""
        self._ids.extend([row[1] for row in rows])
        self._timestamps.extend([math.nan if row[2] is None else row[2] for row in rows])
        self._positions.extend([_position(row[5]) for row in rows])

    def _check_rows(self, keep=None, batch: int = 4096) -> VerifyReport:
        """Checksum every record, streamed in insertion order (one batch in memory at a time); ``keep`` gets
        each batch of intact rows."""
        bad, seqs, good = [], set(), []
        n_good = 0
        for row in self._scan_rows():
            seqs.add(row[0])
            if _record_crc(row[1:10]) != row[10]:
                bad.append(row[1])
                continue
            n_good += 1
            if keep is not None:
                good.append(row)
                if len(good) == batch:
                    keep(good)
                    good = []
        if good:
            keep(good)
        missing = sorted(set(range(1, self._last_seq() + 1)) - seqs)
        return VerifyReport(n_good=n_good, bad_ids=bad, missing_seqs=missing)

    def _scan_rows(self):
        """All rows in insertion order, one at a time; if the table cannot be scanned through, the rest is
        read row by row, skipping the unreadable ones (their insertion slots then show up as missing)."""
        last = 0
        try:
            for row in self._conn.execute(f"SELECT {_COLUMNS} FROM keyframes ORDER BY seq"):
                last = row[0]
                yield row
            return
        except sqlite3.DatabaseError:
            pass
        for seq in range(last + 1, self._last_seq() + 1):
            try:
                row = self._conn.execute(f"SELECT {_COLUMNS} FROM keyframes WHERE seq = ?", (seq,)).fetchone()
            except sqlite3.DatabaseError:
                continue
            if row is not None:
                yield row

    def _last_seq(self) -> int:
        try:
            row = self._conn.execute("SELECT seq FROM sqlite_sequence WHERE name = 'keyframes'").fetchone()
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"{self.path}: storage damaged beyond record level ({exc})") from exc
        return int(row[0]) if row else 0

    # --- writing -----------------------------------------------------------------------------------
    @contextmanager
    def _transaction(self, what: str):
        """One atomic write: committed whole when the block ends, rolled back on any exception."""
        try:
            self._conn.execute("BEGIN IMMEDIATE")
            yield self._conn
            self._conn.execute("COMMIT")
        except BaseException as exc:
            if self._conn.in_transaction:
                self._conn.execute("ROLLBACK")
            if isinstance(exc, sqlite3.DatabaseError):
                raise DatabaseError(f"{self.path}: could not {what} ({exc})") from exc
            raise

    def add(self, keyframe: PlaceRecord, note: dict | None = None) -> None:
        """Store one keyframe durably: when this returns the keyframe survives a crash of the process.
        ``note`` (JSON-able) is stored under the keyframe's id in the same transaction: both or neither."""
        self.add_many([keyframe], [note])

    def add_many(self, keyframes: list[PlaceRecord], notes: list | None = None) -> None:
        """Store keyframes (and per keyframe an optional note) in one transaction: all or none, one fsync;
        the bulk path for building a large store."""
        notes = [None] * len(keyframes) if notes is None else list(notes)
        if len(notes) != len(keyframes):
            raise DatabaseError(f"{self.path}: {len(keyframes)} keyframes but {len(notes)} notes")
        if not keyframes:
            return
        ids = np.array([int(k.id) for k in keyframes], dtype=np.int64)
        unique, counts = np.unique(ids, return_counts=True)
        taken = unique[(counts > 1) | np.isin(unique, self._ids.values)]
        if len(taken):
            raise DatabaseError(f"{self.path}: keyframe id {_listing(taken.tolist())} is already stored")
        new_meta, records = {}, []
        for keyframe in keyframes:
            fields, more_meta = self._record(keyframe, {**self.meta, **new_meta})
            new_meta.update(more_meta)
            records.append((*fields, _record_crc(fields)))
        note_rows = [self._note_row(k.id, n) for k, n in zip(keyframes, notes, strict=True) if n is not None]
        what = f"store keyframe {ids[0]}" if len(ids) == 1 else f"store keyframes {ids[0]}..{ids[-1]}"
        with self._transaction(what) as conn:
            conn.executemany("INSERT INTO meta VALUES (?, ?)", new_meta.items())
            conn.executemany(
                f"INSERT INTO keyframes ({_COLUMNS.removeprefix('seq, ')}) VALUES ({', '.join('?' * 10)})", records
            )
            if note_rows:
                conn.execute(_NOTES_SCHEMA)
                conn.executemany("INSERT INTO notes VALUES (?, ?, ?)", note_rows)
        self.meta.update(new_meta)
        self._mirror([(None, *record) for record in records])

    def _record(self, keyframe: PlaceRecord, meta: dict) -> tuple[tuple, dict]:
        """A keyframe's stored fields (column order, without seq and crc) and the meta entries it adds."""
        latent = np.asarray(keyframe.latent, dtype=np.float32)
        descriptor = np.ascontiguousarray(keyframe.descriptor, dtype=np.float32).ravel()
        if latent.ndim != 3:
            raise DatabaseError(f"keyframe {keyframe.id}: latent must be C x h x w, got shape {latent.shape}")
        if not (np.all(np.isfinite(latent)) and np.all(np.isfinite(descriptor))):
            raise DatabaseError(f"keyframe {keyframe.id}: latent or descriptor contains NaN or Inf")
        new_meta = self._check_shapes(keyframe.id, latent.shape, descriptor.size, meta)
        codes, scale, offset = quantize_latent(latent)
        plane = np.zeros(4) if keyframe.plane is None else np.asarray(keyframe.plane, np.float64).ravel()
        canonical = np.array([keyframe.roll_deg, keyframe.pitch_deg, *plane, keyframe.sensor_height])
        pose = None
        if keyframe.pose_prior is not None:
            pose_array = np.asarray(keyframe.pose_prior, dtype=np.float64)
            if pose_array.shape != (4, 4) or not np.all(np.isfinite(pose_array)):
                raise DatabaseError(f"keyframe {keyframe.id}: pose prior must be a finite 4 x 4 matrix")
            pose = pose_array.tobytes()
        fields = (
            int(keyframe.id),
            None if keyframe.timestamp is None else float(keyframe.timestamp),
            str(keyframe.source),
            canonical.tobytes(),
            pose,
            descriptor.tobytes(),
            scale.tobytes(),
            offset.tobytes(),
            self._cctx.compress(codes.tobytes()),
        )
        return fields, new_meta

    def add_note(self, note_id: int, note: dict) -> None:
        """Store a JSON-able note under an id, durably (e.g. why a scan became no keyframe); one per id."""
        row = self._note_row(note_id, note)
        with self._transaction(f"store note {note_id}") as conn:
            conn.execute(_NOTES_SCHEMA)
            conn.execute("INSERT INTO notes VALUES (?, ?, ?)", row)

    @staticmethod
    def _note_row(note_id, note: dict) -> tuple:
        try:
            text = json.dumps(note, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise DatabaseError(f"note {note_id}: not JSON-serializable ({exc})") from exc
        return int(note_id), text, _record_crc((int(note_id), text))

    def set_meta(self, values: dict) -> None:
        """Store (or replace) string metadata entries, e.g. the settings a store was built with."""
        reserved = sorted(set(values) & set(_RESERVED_META))
        if reserved:
            raise DatabaseError(f"{self.path}: metadata {reserved} is kept by the database itself")
        values = {str(key): str(value) for key, value in values.items()}
        with self._transaction("store metadata") as conn:
            conn.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)", values.items())
        self.meta.update(values)

    def _check_shapes(self, keyframe_id, latent_shape, descriptor_dim, meta: dict) -> dict:
        """The first keyframe fixes the latent shape and descriptor size (returned as new meta entries);
        later ones must match those in ``meta``."""
        shape = "x".join(map(str, latent_shape))
        if "latent_shape" not in meta:
            return {"latent_shape": shape, "descriptor_dim": str(descriptor_dim)}
        if meta["latent_shape"] != shape or meta["descriptor_dim"] != str(descriptor_dim):
            held = f"latent {meta['latent_shape']} / descriptor {meta['descriptor_dim']}"
            raise DatabaseError(
                f"{self.path}: keyframe {keyframe_id} has latent {shape} / descriptor {descriptor_dim}, the "
                f"database holds {held} (another model configuration?)"
            )
        return {}

    # --- reading -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._ids)

    def __contains__(self, keyframe_id) -> bool:
        return bool(np.any(self._ids.values == int(keyframe_id)))

    @property
    def ids(self) -> np.ndarray:
        """Keyframe ids of the intact records, in insertion order (read-only)."""
        return self._ids.values

    @property
    def descriptors(self) -> np.ndarray:
        """N x D float32 global descriptors, in insertion order (read from the store: N x D x 4 bytes)."""
        batches = list(self.descriptor_batches())
        return (
            np.concatenate(batches)
            if batches
            else np.zeros((0, int(self.meta.get("descriptor_dim", 0))), dtype=np.float32)
        )

    def descriptor_batches(self, batch: int = 65536, start: int = 0):
        """The intact records' descriptors in insertion order from the ``start``-th on, ``batch`` x D float32 at a
        time (for building an index without holding them twice; ``start`` extends one that holds the first)."""
        skip = set(self.corrupt_ids)
        clean = not skip and not self.missing_seqs  # then the k-th record has seq k: skip the first by seq
        drop = 0 if clean else start
        rows = []
        try:
            for keyframe_id, descriptor in self._conn.execute(
                "SELECT id, descriptor FROM keyframes WHERE seq > ? ORDER BY seq", (start if clean else 0,)
            ):
                if keyframe_id in skip:
                    continue
                if drop:
                    drop -= 1
                    continue
                rows.append(descriptor)
                if len(rows) == batch:
                    yield np.frombuffer(b"".join(rows), dtype=np.float32).reshape(batch, -1)
                    rows = []
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"{self.path}: could not read the descriptors ({exc})") from exc
        if rows:
            yield np.frombuffer(b"".join(rows), dtype=np.float32).reshape(len(rows), -1)

    @property
    def positions(self) -> np.ndarray:
        """N x 3 pose-prior positions (NaN rows for keyframes without a prior; read-only)."""
        return self._positions.values

    @property
    def timestamps(self) -> np.ndarray:
        return self._timestamps.values

    @property
    def latent_shape(self) -> tuple[int, ...] | None:
        shape = self.meta.get("latent_shape")
        return None if shape is None else tuple(int(v) for v in shape.split("x"))

    def get(self, keyframe_id) -> PlaceRecord:
        return self.get_many([keyframe_id])[0]

    def get_many(self, keyframe_ids) -> list[PlaceRecord]:
        """Keyframes by id, in the order asked; a damaged record raises CorruptRecordError naming it."""
        keyframe_ids = [int(k) for k in keyframe_ids]
        if not keyframe_ids:
            return []
        marks = ",".join("?" * len(keyframe_ids))
        try:
            rows = self._conn.execute(f"SELECT {_COLUMNS} FROM keyframes WHERE id IN ({marks})", keyframe_ids)
            by_id = {row[1]: row for row in rows}
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"{self.path}: could not read keyframes {keyframe_ids[:10]} ({exc})") from exc
        missing = [k for k in keyframe_ids if k not in by_id]
        if missing:
            raise DatabaseError(f"{self.path}: no keyframe with id {missing[:10]}")
        return [self._decode(by_id[k]) for k in keyframe_ids]

    def latents(self, keyframe_ids) -> np.ndarray:
        """B x C x h x w float32 dequantized latents of the given ids."""
        return np.stack([k.latent for k in self.get_many(keyframe_ids)])

    def notes(self) -> dict[int, dict]:
        """Every note by id, in id order; damaged ones raise CorruptRecordError naming them."""
        try:
            if self._conn.execute("SELECT 1 FROM sqlite_master WHERE name = 'notes'").fetchone() is None:
                return {}
            rows = self._conn.execute("SELECT id, note, crc FROM notes ORDER BY id").fetchall()
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"{self.path}: could not read the notes ({exc})") from exc
        bad = [note_id for note_id, text, crc in rows if _record_crc((note_id, text)) != crc]
        if bad:
            raise CorruptRecordError(
                self.path, bad, [], f"{self.path}: note(s) {_listing(bad)} damaged (checksum mismatch)"
            )
        return {note_id: json.loads(text) for note_id, text, _ in rows}

    def _decode(self, row) -> PlaceRecord:
        if _record_crc(row[1:10]) != row[10]:
            raise CorruptRecordError(
                self.path,
                [row[1]],
                [],
                f"{self.path}: keyframe {row[1]} is damaged (checksum mismatch); the other records are unaffected",
            )
        _, keyframe_id, timestamp, source, canonical, pose, descriptor, scale, offset, latent, _ = row
        shape = self.latent_shape
        scale = np.frombuffer(scale, dtype=np.float32)
        offset = np.frombuffer(offset, dtype=np.float32)
        codes = np.frombuffer(self._dctx.decompress(latent), dtype=np.uint8).reshape(shape)
        canonical = np.frombuffer(canonical, dtype=np.float64)
        return PlaceRecord(
            id=keyframe_id,
            latent=dequantize_latent(codes, scale, offset),
            descriptor=np.frombuffer(descriptor, dtype=np.float32).copy(),
            roll_deg=float(canonical[0]),
            pitch_deg=float(canonical[1]),
            plane=canonical[2:6].copy(),
            sensor_height=float(canonical[6]),
            timestamp=timestamp,
            pose_prior=None if pose is None else np.frombuffer(pose, dtype=np.float64).reshape(4, 4).copy(),
            source=source,
        )

    # --- derived files -----------------------------------------------------------------------------
    def save_derived(self, name: str, write, rows: int, settings: dict) -> None:
        """Keep a file derived from the first ``rows`` records: ``write(path)`` fills a temporary file, which
        replaces ``<db>.<name>`` once flushed to disk; its SHA-256, size, ``rows`` and ``settings`` (JSON) then
        go into the metadata.  A crash in between leaves a file whose hash the store does not know: rebuilt."""
        target = derived_path(self.path, name)
        scratch = target.with_name(f"{target.name}.tmp")
        try:
            write(scratch)
            with open(scratch, "rb+") as handle:
                os.fsync(handle.fileno())
            record = {
                "sha256": _file_sha256(scratch),
                "bytes": scratch.stat().st_size,
                "rows": int(rows),
                "settings": settings,
            }
            os.replace(scratch, target)
        except OSError as exc:
            scratch.unlink(missing_ok=True)
            raise DatabaseError(f"{target}: could not write the derived file ({exc})") from exc
        self.set_meta({_DERIVED_META + name: json.dumps(record, sort_keys=True)})

    def derived(self, name: str, settings: dict) -> tuple[Path, int] | None:
        """The derived file ``name`` and how many leading records it covers, if it is the one this store recorded
        (same size and SHA-256), was made with ``settings`` and covers no more records than the store holds
        intact; else None, with the reason logged (a warning for a missing, damaged or foreign file)."""
        text = self.meta.get(_DERIVED_META + name)
        path = derived_path(self.path, name)
        if text is None:
            return None
        record = json.loads(text)
        if record["settings"] != settings:
            log.info("%s: made with other settings (%s, now %s); rebuilding it", path, record["settings"], settings)
            return None
        problem = None
        if self.corrupt_ids or self.missing_seqs:
            problem = "the store has damaged records"
        elif record["rows"] > len(self):
            problem = f"it covers {record['rows']} keyframes, the store holds {len(self)} (another store's?)"
        elif not path.is_file():
            problem = "the file is missing"
        elif path.stat().st_size != record["bytes"] or _file_sha256(path) != record["sha256"]:
            problem = "its contents differ from those recorded (damaged or replaced)"
        if problem:
            log.warning("%s: not used, %s; rebuilding it", path, problem)
            return None
        return path, int(record["rows"])

    # --- checks and statistics ---------------------------------------------------------------------
    def verify(self) -> VerifyReport:
        """Re-read the whole store: checksum every record and find insertion slots that cannot be read."""
        return self._check_rows()

    def stats(self) -> dict:
        """Keyframe count and bytes per keyframe: record payload and whole file (SQLite overhead included)."""
        n = len(self)
        try:
            payload = self._conn.execute(
                "SELECT COALESCE(SUM(LENGTH(canonical) + COALESCE(LENGTH(pose), 0) + LENGTH(descriptor) + "
                "LENGTH(scale) + LENGTH(offset) + LENGTH(latent) + LENGTH(source) + 24), 0), "
                "COALESCE(SUM(LENGTH(latent)), 0) FROM keyframes"
            ).fetchone()
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"{self.path}: could not compute statistics ({exc})") from exc
        self._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        on_disk = sum(p.stat().st_size for p in (self.path, Path(f"{self.path}-wal")) if p.is_file())
        return {
            "keyframes": n,
            "bytes_per_keyframe": payload[0] / n if n else 0.0,
            "latent_bytes_per_keyframe": payload[1] / n if n else 0.0,
            "file_bytes_per_keyframe": on_disk / n if n else 0.0,
        }

    def close(self) -> None:
        if getattr(self, "_conn", None) is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
