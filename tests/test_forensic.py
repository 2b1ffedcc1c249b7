"""The forensic log: hash chain, tamper detection, durability under SIGKILL."""

import itertools
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from whydrive.serve import forensic
from whydrive.serve.forensic import GENESIS, ForensicLog


def _fill(db, n=5):
    log = ForensicLog(db)
    for i in range(n):
        log.append({"t_s": 100.0 + i, "kind": "question", "question": f"q{i}", "answer": "a",
                    "top5": [{"answer": "a", "p": 0.5}]})
    log.close()


def test_chain_links_and_verifies(tmp_path):
    db = tmp_path / "f.db"
    _fill(db)
    recs = forensic.show(db)
    assert [r["seq"] for r in recs] == [1, 2, 3, 4, 5]
    assert recs[0]["prev_hash"] == GENESIS
    assert all(b["prev_hash"] == a["hash"] for a, b in itertools.pairwise(recs))
    ok, msg = forensic.verify(db)
    assert ok, msg
    assert [r["seq"] for r in forensic.show(db, 101.0, 103.0)] == [2, 3, 4]
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_batches_chain_like_single_records(tmp_path):
    log = ForensicLog(tmp_path / "f.db")
    log.append({"t_s": 1.0, "kind": "auto"})
    batch = log.append_many([{"t_s": 2.0 + i, "kind": "question", "question": f"q{i}"}
                             for i in range(4)])
    log.append({"t_s": 9.0, "kind": "auto"})
    with pytest.raises(ValueError, match="needs 't_s' and 'kind'"):
        log.append_many([{"t_s": 10.0, "kind": "question"}, {"kind": "question"}])
    log.close()
    recs = forensic.show(tmp_path / "f.db")
    assert [r["seq"] for r in recs] == [1, 2, 3, 4, 5, 6]  # the refused batch left nothing
    assert [r["hash"] for r in recs[1:5]] == [r["hash"] for r in batch]
    assert all(b["prev_hash"] == a["hash"] for a, b in itertools.pairwise(recs))
    assert forensic.verify(tmp_path / "f.db")[0]


@pytest.mark.parametrize("attack,where", [
    ("UPDATE records SET body = replace(body, '\"q2\"', '\"q7\"') WHERE seq = 3", "record 3"),
    ("DELETE FROM records WHERE seq = 2", "record 3"),
    ("UPDATE records SET t_s = 1 WHERE seq = 4", "record 4"),
    ("INSERT INTO records SELECT 6, t_s, kind, body, hash, hash FROM records WHERE seq = 5",
     "record 6"),
])
def test_any_edit_insertion_or_deletion_is_named(tmp_path, attack, where):
    db = tmp_path / "f.db"
    _fill(db)
    conn = sqlite3.connect(db)
    conn.execute(attack)
    conn.commit()
    conn.close()
    ok, msg = forensic.verify(db)
    assert not ok and msg.startswith(where + ":"), msg


def test_one_byte_edited_in_the_file_fails_verify(tmp_path):
    db = tmp_path / "f.db"
    _fill(db)
    conn = sqlite3.connect(db)
    conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    conn.close()
    data = bytearray(db.read_bytes())
    i = data.find(b'"q3"')
    assert i > 0
    data[i + 2] = ord("9")  # one byte, on disk, as a hex editor would
    db.write_bytes(bytes(data))
    ok, msg = forensic.verify(db)
    assert not ok and "record 4" in msg, msg


def test_truncated_tail_caught_with_noted_head(tmp_path):
    db = tmp_path / "f.db"
    _fill(db)
    head = forensic.show(db)[-1]["hash"]
    conn = sqlite3.connect(db)
    conn.execute("DELETE FROM records WHERE seq = 5")
    conn.commit()
    conn.close()
    assert forensic.verify(db)[0]  # a shorter chain is still a chain...
    ok, msg = forensic.verify(db, expect_head=head)
    assert not ok and "removed" in msg  # ...but not the one noted down


def test_export_round_trips(tmp_path):
    db = tmp_path / "f.db"
    _fill(db, 3)
    assert forensic.export(db, "jsonl", tmp_path / "o.jsonl") == 3
    lines = [json.loads(x) for x in (tmp_path / "o.jsonl").read_text().splitlines()]
    assert lines == forensic.show(db)
    assert forensic.export(db, "csv", tmp_path / "o.csv") == 3
    assert (tmp_path / "o.csv").read_text().splitlines()[0].count(",") >= 5
    with pytest.raises(ValueError):
        forensic.export(db, "xml", tmp_path / "o.xml")


WRITER = """
import sys
from whydrive.serve.forensic import ForensicLog
log = ForensicLog(sys.argv[1])
i = 0
while True:
    r = log.append({"t_s": float(i), "kind": "question", "question": "x" * 200})
    print(r["seq"], flush=True)
    i += 1
"""


def test_sigkill_while_logging_loses_no_committed_record(tmp_path):
    db = tmp_path / "f.db"
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(db)], stdout=subprocess.PIPE,
                         text=True)
    acked = 0
    deadline = time.monotonic() + 30
    while acked < 50 and time.monotonic() < deadline:
        acked = int(p.stdout.readline())
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert acked >= 50
    ok, msg = forensic.verify(db)
    assert ok, msg
    assert len(forensic.show(db)) >= acked  # everything reported committed is there
