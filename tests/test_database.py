"""PlaceDatabase: round trip, notes and metadata, quantization error, crash safety (SIGKILL), corruption,
version checks."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

from findernet.database import PlaceDatabase, PlaceRecord, dequantize_latent, derived_path, quantize_latent
from findernet.errors import CorruptRecordError, DatabaseError


def make_keyframe(k: int, rng: np.random.Generator, with_pose: bool = True) -> PlaceRecord:
    latent = np.maximum(rng.normal(size=(4, 12, 12)), 0).astype(np.float32) * (k + 1)
    descriptor = rng.normal(size=32).astype(np.float32)
    pose = np.eye(4)
    pose[:3, 3] = [k * 2.0, -k, 0.5]
    return PlaceRecord(
        id=100 + k,
        latent=latent,
        descriptor=descriptor / np.linalg.norm(descriptor),
        roll_deg=0.5 * k,
        pitch_deg=-0.25 * k,
        plane=np.array([0.01, 0.02, 0.999, 1.73]),
        sensor_height=1.73,
        timestamp=10.0 + k,
        pose_prior=pose if with_pose else None,
        source=f"velodyne/{k:06d}.bin",
    )


@pytest.fixture
def filled(tmp_path):
    rng = np.random.default_rng(3)
    keyframes = [make_keyframe(k, rng, with_pose=k != 2) for k in range(6)]
    path = tmp_path / "places.db"
    with PlaceDatabase(path) as db:
        for keyframe in keyframes:
            db.add(keyframe)
    return path, keyframes


def test_round_trip_after_reopen(filled):
    path, keyframes = filled
    with PlaceDatabase(path, create=False) as db:
        assert len(db) == len(keyframes)
        np.testing.assert_array_equal(db.ids, [k.id for k in keyframes])
        assert np.isnan(db.positions[2]).all() and db.positions[3].tolist() == [6.0, -3.0, 0.5]
        for original, stored in zip(keyframes, db.get_many(db.ids[::-1])[::-1], strict=True):
            assert stored.id == original.id and stored.source == original.source
            assert stored.timestamp == original.timestamp
            assert (stored.roll_deg, stored.pitch_deg, stored.sensor_height) == (
                original.roll_deg,
                original.pitch_deg,
                original.sensor_height,
            )
            np.testing.assert_array_equal(stored.plane, original.plane)
            np.testing.assert_array_equal(stored.descriptor, original.descriptor)
            if original.pose_prior is None:
                assert stored.pose_prior is None
            else:
                np.testing.assert_array_equal(stored.pose_prior, original.pose_prior)
            span = original.latent.max() - original.latent.min()
            assert np.abs(stored.latent - original.latent).max() <= span / 510 * 1.001
        stats = db.stats()
        assert stats["keyframes"] == 6 and 0 < stats["latent_bytes_per_keyframe"] < 4 * 12 * 12


def test_quantization_error_is_half_a_step_per_channel():
    rng = np.random.default_rng(0)
    latent = (rng.normal(size=(4, 50, 50)) * np.array([1, 10, 0.1, 0])[:, None, None]).astype(np.float32)
    codes, scale, offset = quantize_latent(latent)
    error = np.abs(dequantize_latent(codes, scale, offset) - latent).reshape(4, -1).max(axis=1)
    assert codes.dtype == np.uint8
    assert np.all(error <= scale / 2 * 1.001 + 1e-7)
    assert error[3] == 0.0  # constant channel is exact
    relative = error[:3] / np.ptp(latent[:3].reshape(3, -1), axis=1)
    assert np.all(relative < 0.0025)


def test_rejects_duplicates_and_shape_changes(tmp_path):
    rng = np.random.default_rng(1)
    with PlaceDatabase(tmp_path / "p.db") as db:
        db.add(make_keyframe(0, rng))
        with pytest.raises(DatabaseError, match="already stored"):
            db.add(make_keyframe(0, rng))
        other = make_keyframe(1, rng)
        other.latent = other.latent[:, :6]
        with pytest.raises(DatabaseError, match="another model configuration"):
            db.add(other)
        assert len(db) == 1


def test_notes_and_metadata(tmp_path):
    rng = np.random.default_rng(2)
    path = tmp_path / "p.db"
    with PlaceDatabase(path) as db:
        assert db.notes() == {}  # no notes table until the first note
        db.add(make_keyframe(0, rng))
        db.add(make_keyframe(1, rng), note={"match": None, "score": float("nan")})
        db.add_note(7, {"skipped": "unreadable"})
        with pytest.raises(DatabaseError, match="note 7"):
            db.add_note(7, {"again": True})
        with pytest.raises(DatabaseError, match="JSON"):
            db.add(make_keyframe(2, rng), note={"array": np.zeros(2)})
        assert len(db) == 2  # the keyframe of the refused note was not stored either
        db.set_meta({"detect_settings": '{"a": 1}'})
        with pytest.raises(DatabaseError, match="kept by the database"):
            db.set_meta({"latent_shape": "1x1x1"})
    with PlaceDatabase(path, create=False) as db:
        notes = db.notes()
        assert list(notes) == [7, 101]  # id order
        assert notes[7] == {"skipped": "unreadable"} and np.isnan(notes[101]["score"])
        assert db.meta["detect_settings"] == '{"a": 1}' and db.meta["latent_shape"] == "4x12x12"
    with sqlite3.connect(path) as conn:
        conn.execute('UPDATE notes SET note = \'{"skipped": "readable"}\' WHERE id = 7')
    conn.close()
    with PlaceDatabase(path, create=False) as db, pytest.raises(CorruptRecordError, match="note.*7") as info:
        db.notes()
    assert info.value.record_ids == [7]


CRASH_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    from findernet.database import PlaceDatabase, PlaceRecord
    rng = np.random.default_rng(0)
    db = PlaceDatabase(sys.argv[1])
    for k in range(100000):
        latent = rng.random((4, 50, 50), dtype=np.float32)
        db.add(PlaceRecord(id=k, latent=latent, descriptor=rng.random(64, dtype=np.float32)), note={"k": k})
        print(k, flush=True)
    """
)


def test_sigkill_while_adding_keeps_every_returned_add(tmp_path):
    path = tmp_path / "crash.db"
    child = subprocess.Popen([sys.executable, "-c", CRASH_SCRIPT, str(path)], stdout=subprocess.PIPE, text=True)
    printed = []
    try:
        for line in child.stdout:
            printed.append(int(line))
            if len(printed) >= 40:
                break
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    printed.extend(int(line) for line in child.stdout.read().split())
    assert child.returncode == -signal.SIGKILL and len(printed) >= 40
    with PlaceDatabase(path, create=False) as db:
        stored = set(db.ids.tolist())
        assert set(printed) <= stored
        assert stored == set(range(len(stored)))  # nothing torn: the ids are consecutive from 0
        assert db.notes() == {k: {"k": k} for k in stored}  # each note committed with its keyframe
        assert db.verify().ok
        db.get(printed[-1])


def _flip_byte_inside(path, needle: bytes) -> None:
    data = bytearray(path.read_bytes())
    at = data.find(needle)
    assert at >= 0 and data.find(needle, at + 1) < 0
    data[at + len(needle) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_corrupted_record_is_named_and_others_stay_readable(filled):
    path, keyframes = filled
    with sqlite3.connect(path) as conn:
        (blob,) = conn.execute("SELECT latent FROM keyframes WHERE id = ?", (keyframes[3].id,)).fetchone()
    conn.close()
    _flip_byte_inside(path, blob)
    with pytest.raises(CorruptRecordError, match=f"{keyframes[3].id}") as info:
        PlaceDatabase(path)
    assert info.value.record_ids == [keyframes[3].id] and "5 other keyframes are intact" in str(info.value)
    with pytest.warns(UserWarning, match="damaged"):
        db = PlaceDatabase(path, on_corrupt="skip")
    with db:
        assert db.corrupt_ids == [keyframes[3].id] and len(db) == 5
        report = db.verify()
        assert report.bad_ids == [keyframes[3].id] and report.n_good == 5 and not report.ok
        with pytest.raises(CorruptRecordError, match=f"keyframe {keyframes[3].id} is damaged"):
            db.get(keyframes[3].id)
        for keyframe in keyframes[:3] + keyframes[4:]:
            assert db.get(keyframe.id).source == keyframe.source


def test_lost_record_is_reported_not_silently_dropped(filled):
    path, keyframes = filled
    with sqlite3.connect(path) as conn:
        conn.execute("DELETE FROM keyframes WHERE id = ?", (keyframes[1].id,))
    conn.close()
    with pytest.raises(CorruptRecordError, match="lost insertion slot"):
        PlaceDatabase(path)
    with pytest.warns(UserWarning):
        db = PlaceDatabase(path, on_corrupt="skip")
    with db:
        assert db.missing_seqs == [2] and len(db) == 5
        kept = [k.descriptor for k in keyframes if k.id != keyframes[1].id]
        # counted in intact records, not insertion slots: the 3rd on is keyframes[3] (the 2nd is lost)
        np.testing.assert_array_equal(np.concatenate(list(db.descriptor_batches(start=2))), np.stack(kept[2:]))
        db.save_derived("index", lambda target: target.write_bytes(b"derived bytes"), 4, {})
        assert db.derived("index", {}) is None  # its records may not be those the file was made from


def test_a_derived_file_is_handed_back_only_while_it_verifies(filled, caplog):
    path, _ = filled
    with PlaceDatabase(path) as db:
        db.save_derived("index", lambda target: target.write_bytes(b"derived bytes"), 4, {"cells": 2})
        assert db.derived("index", {"cells": 2}) == (derived_path(path, "index"), 4)
        assert db.derived("index", {"cells": 3}) is None  # other settings
    with PlaceDatabase(path) as db:  # the record is durable
        assert db.derived("index", {"cells": 2}) == (derived_path(path, "index"), 4)
        derived_path(path, "index").write_bytes(b"derived bytez")  # same size, other contents
        with caplog.at_level("WARNING", logger="findernet"):
            assert db.derived("index", {"cells": 2}) is None
        assert "contents differ" in caplog.text
        with pytest.raises(DatabaseError, match="could not write the derived file"):
            db.save_derived("index", lambda target: target.parent.joinpath("no", "such").write_bytes(b""), 4, {})
        assert not derived_path(path, "index.tmp").exists()


def test_other_version_and_foreign_files_are_refused(filled, tmp_path):
    path, _ = filled
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE meta SET value = '99' WHERE key = 'version'")
    conn.close()
    with pytest.raises(DatabaseError, match="version 99"):
        PlaceDatabase(path)
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(b"definitely not sqlite" * 50)
    with pytest.raises(DatabaseError, match="no SQLite header"):
        PlaceDatabase(garbage)
    foreign = tmp_path / "foreign.db"
    with sqlite3.connect(foreign) as conn:
        conn.execute("CREATE TABLE t (x)")
    conn.close()
    with pytest.raises(DatabaseError, match="not a findernet place database"):
        PlaceDatabase(foreign)
    with pytest.raises(DatabaseError, match="no place database"):
        PlaceDatabase(tmp_path / "absent.db", create=False)


def test_blank_file_from_a_killed_creation_becomes_a_new_store(tmp_path):
    path = tmp_path / "blank.db"
    sqlite3.connect(path).execute("VACUUM").connection.close()
    assert path.stat().st_size == 0 or path.read_bytes().startswith(b"SQLite format 3")
    with PlaceDatabase(path) as db:
        assert len(db) == 0 and db.meta["version"] == "1"


def test_random_damage_is_either_refused_or_fully_accounted_for(tmp_path):
    """Garbage written anywhere in the file (or a truncated file) never loses a record silently."""
    rng = np.random.default_rng(7)
    base = tmp_path / "base.db"
    with PlaceDatabase(base) as db:
        for k in range(12):
            db.add(make_keyframe(k, rng))
    original = base.read_bytes()
    for trial in range(16):
        data = bytearray(original)
        if trial % 4 == 0:
            data = data[: int(rng.integers(100, len(data)))]
        else:
            at = int(rng.integers(100, len(data) - 64))
            data[at : at + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        damaged = tmp_path / f"damaged{trial}.db"
        damaged.write_bytes(bytes(data))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                db = PlaceDatabase(damaged, on_corrupt="skip")
        except DatabaseError as exc:
            assert str(damaged) in str(exc)
            continue
        with db:
            assert len(db) + len(db.corrupt_ids) + len(db.missing_seqs) >= 12
            assert len(db.get_many(db.ids)) == len(db)


def test_bulk_add_is_one_transaction_and_descriptors_are_read_on_demand(tmp_path):
    rng = np.random.default_rng(5)
    keyframes = [make_keyframe(k, rng, with_pose=k % 2 == 0) for k in range(9)]
    path = tmp_path / "bulk.db"
    with PlaceDatabase(path) as db:
        db.add_many(keyframes[:7], [{"k": k} if k % 3 == 0 else None for k in range(7)])
        with pytest.raises(DatabaseError, match="already stored"):
            db.add_many([keyframes[7], keyframes[2]])  # one id taken: neither is stored
        with pytest.raises(DatabaseError, match="already stored"):
            db.add_many([keyframes[7], keyframes[7]])
        assert len(db) == 7 and 107 not in db and 102 in db
        db.add_many(keyframes[7:])
        assert not db.ids.flags.writeable and not db.positions.flags.writeable
    with PlaceDatabase(path, create=False) as db:
        np.testing.assert_array_equal(db.ids, [k.id for k in keyframes])
        assert db.notes() == {100: {"k": 0}, 103: {"k": 3}, 106: {"k": 6}}
        assert np.isnan(db.positions[1]).all() and db.positions[4].tolist() == [8.0, -4.0, 0.5]
        batches = list(db.descriptor_batches(batch=4))
        assert [len(b) for b in batches] == [4, 4, 1]
        np.testing.assert_array_equal(
            np.concatenate(list(db.descriptor_batches(start=6))), np.stack([k.descriptor for k in keyframes[6:]])
        )
        np.testing.assert_array_equal(np.concatenate(batches), np.stack([k.descriptor for k in keyframes]))
        np.testing.assert_array_equal(db.descriptors, np.concatenate(batches))
