"""The run store: rows commit one by one, reopen, resume keys, refusal on other settings."""

from __future__ import annotations

import sqlite3

import pytest

from xres.errors import XresError
from xres.store import DB_NAME, PairRow, RunStore, resolve_run

MANIFEST = {
    "method": "fake",
    "method_config": {"k": 1},
    "dataset": "hpatches",
    "dataset_fingerprint": "abc",
    "resolutions": [320, 640],
    "top": 10,
    "device": "cpu",
    "xres_version": "0",
}


def row(res, pair, **kw):
    return PairRow(resolution=res, pair=pair, split=pair[0], **kw)


def test_create_add_reopen(tmp_path):
    store = RunStore.create(tmp_path / "run", MANIFEST)
    assert store.manifest == MANIFEST
    store.add_row(
        row(
            640,
            "v_b/1-2",
            n_matches=3,
            correct=[1] * 10,
            seconds=0.5,
            peak_mem_bytes=123,
            matches_path="matches/640/v_b/1-2.npz",
        )
    )
    store.add_row(row(320, "i_a/1-3", status="failed", reason="corrupt"))
    # another connection sees both rows: each was committed on its own
    other = sqlite3.connect(tmp_path / "run" / DB_NAME)
    assert other.execute("SELECT COUNT(*) FROM pair_rows").fetchone()[0] == 2
    other.close()
    store.close()
    with RunStore.open(tmp_path / "run" / DB_NAME) as again:  # the .sqlite works too
        assert again.done_keys() == {(640, "v_b/1-2"), (320, "i_a/1-3")}
        rows = again.rows()
        assert [r.resolution for r in rows] == [320, 640]
        assert rows[1] == row(
            640,
            "v_b/1-2",
            n_matches=3,
            correct=[1] * 10,
            seconds=0.5,
            peak_mem_bytes=123,
            matches_path="matches/640/v_b/1-2.npz",
        )
        assert again.rows(resolution=320)[0].reason == "corrupt"
        assert again.resolutions() == [320, 640]
        assert again.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_same_key_twice_is_one_row(tmp_path):
    store = RunStore.create(tmp_path / "run", MANIFEST)
    store.add_row(row(320, "i_a/1-2", n_matches=1))
    store.add_row(row(320, "i_a/1-2", n_matches=2))
    assert [r.n_matches for r in store.rows()] == [2]


def test_refusals(tmp_path):
    store = RunStore.create(tmp_path / "run", MANIFEST)
    store.check_compatible(dict(MANIFEST, xres_version="1"))  # not an identity key
    with pytest.raises(XresError, match=r"top: stored 10, now 20.*--run NEWNAME"):
        store.check_compatible(dict(MANIFEST, top=20))
    with pytest.raises(XresError, match="already exists.*--run NEWNAME"):
        RunStore.create(tmp_path / "run", MANIFEST)
    with pytest.raises(FileNotFoundError, match="no xres run"):
        RunStore.open(tmp_path / "nothing")
    bad = tmp_path / "bad"
    bad.mkdir()
    sqlite3.connect(bad / DB_NAME).execute("CREATE TABLE t (x)").connection.commit()
    with pytest.raises(XresError, match="not an xres run store"):
        RunStore.open(bad)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(XresError, match="cannot write the run folder"):
        RunStore.create(blocker / "run", MANIFEST)


def test_row_validation_and_resolve():
    with pytest.raises(ValueError, match="split"):
        PairRow(resolution=1, pair="x/1-2", split="q")
    with pytest.raises(ValueError, match="10 counts"):
        PairRow(resolution=1, pair="i_x/1-2", split="i", correct=[1, 2])
    assert resolve_run("a/b/results.sqlite").as_posix() == "a/b"
    assert resolve_run("a/b").as_posix() == "a/b"


def test_delete_rows_by_status(tmp_path):
    with RunStore.create(tmp_path / "run", MANIFEST) as store:
        store.add_row(row(320, "i_a/1-2", n_matches=1))
        store.add_row(row(320, "v_b/1-2", status="oom"))
        store.add_row(row(640, "v_b/1-2", status="oom"))
        store.add_row(row(640, "i_a/1-2", status="failed", reason="corrupt"))
        assert store.delete_rows(("oom",)) == {"oom": 2}
        assert store.done_keys() == {(320, "i_a/1-2"), (640, "i_a/1-2")}
        assert store.delete_rows(("failed", "oom"), table="inloc_rows") == {"failed": 0, "oom": 0}
        with pytest.raises(ValueError, match="statuses must be among"):
            store.delete_rows(("done",))
        assert store.delete_rows(("failed", "oom")) == {"failed": 1, "oom": 0}
        assert [(r.resolution, r.status) for r in store.rows()] == [(320, "ok")]
