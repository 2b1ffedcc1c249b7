"""The signed forensic log against an adversary who holds the file: rewrites with every hash
recomputed, truncation, forged checkpoints, the wrong key; the key file; `log key`, `log
verify` and `log show`; and a real dashboard writing checkpoints and a witness file. Real
Ed25519 (cryptography) and real SQLite throughout."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import socket
import sqlite3
import stat
import time
from pathlib import Path

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.serialization import load_pem_public_key
from typer.testing import CliRunner

from whydrive.cli import app
from whydrive.serve import forensic
from whydrive.serve.forensic import ForensicLog
from whydrive.serve.signing import (
    KEY_ENV,
    Signer,
    default_key_path,
    fingerprint,
    load_key,
    load_or_create_key,
    pub_path,
    public_pem,
    read_witness,
)

runner = CliRunner()


def _signer(path: Path) -> Signer:
    return Signer(load_or_create_key(path)[0], path)


def _records(log: ForensicLog, n: int, start: int = 0) -> None:
    for i in range(start, start + n):
        log.append({"t_s": 1_700_000_000.0 + i, "kind": "question", "question": f"q{i}?",
                    "answer": "The car is turning left because the road bends.",
                    "top5": [{"answer": "a", "p": 0.6}], "action": "go_straight",
                    "agree": False})


def _signed_log(tmp: Path, n: int, every: int = 3, close: bool = True,
                key: Path | None = None) -> tuple[Path, Path, Path, Signer]:
    """A log of `n` records signed every `every` (and at close): (db, witness, a trusted
    copy of the public key kept away from the log, signer)."""
    db, witness, trusted = tmp / "forensic.db", tmp / "witness.jsonl", tmp / "trusted.pub"
    signer = _signer(key or tmp / "keys" / "a.key")
    log = ForensicLog(db, signer=signer, checkpoint_every=every, witness=witness)
    _records(log, n)
    if close:
        log.close()
    trusted.write_text(public_pem(signer.public))
    return db, witness, trusted, signer


def _sql(db: Path, *statements: str) -> None:
    conn = sqlite3.connect(db)
    for s in statements:
        conn.execute(s)
    conn.commit()
    conn.close()


def _rechain(db: Path, edit) -> None:
    """The adversary of issue 19, working from the module docstring alone: `edit(seq,
    content, new_prev_hash)` changes bodies, then every prev_hash and hash from the edit on
    is recomputed as SHA-256 over the previous hash, a newline and the canonical JSON."""
    conn = sqlite3.connect(db)
    prev = "0" * 64
    for seq, body in conn.execute("SELECT seq, body FROM records ORDER BY seq").fetchall():
        content = json.loads(body)
        edit(seq, content, prev)
        body = json.dumps(content, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
        h = hashlib.sha256(f"{prev}\n{body}".encode()).hexdigest()
        conn.execute("UPDATE records SET body = ?, t_s = ?, prev_hash = ?, hash = ? "
                     "WHERE seq = ?", (body, content["t_s"], prev, h, seq))
        prev = h
    conn.commit()
    conn.close()


def _agreeing_answer(seq: int, content: dict, prev: str) -> None:
    if seq == 1:
        content["answer"] = "The car is going straight because the road is clear."
        content["agree"] = True


def _verify_cli(*args: str):
    return runner.invoke(app, ["log", "verify", *map(str, args)])


# ---- the adversary's rewrite --------------------------------------------------------------


def test_rewrite_with_every_hash_recomputed_is_caught_by_the_signature(tmp_path):
    db, _, trusted, _ = _signed_log(tmp_path, 5)  # records 1-3, checkpoint 4, 5-6, checkpoint 7
    copy = tmp_path / "copy.db"
    shutil.copy(db, copy)

    # Only the hashes recomputed: the chain holds, the first checkpoint's signed head does not.
    _rechain(copy, _agreeing_answer)
    assert forensic.show(copy)[0]["agree"] is True
    res = _verify_cli("--db", copy, "--pubkey", trusted)
    assert res.exit_code == 1
    assert res.stdout.startswith("record 4: the head this checkpoint signed is not record 3's")

    # The checkpoints' heads rewritten too: the signature is what fails now.
    def heads_too(seq: int, content: dict, prev: str) -> None:
        _agreeing_answer(seq, content, prev)
        if content["kind"] == "checkpoint":
            content["head"] = prev

    shutil.copy(db, copy)
    _rechain(copy, heads_too)
    res = _verify_cli("--db", copy, "--pubkey", trusted)
    assert res.exit_code == 1, res.stdout
    assert res.stdout.startswith("record 4: the checkpoint's signature does not verify")
    assert "the log up to record 3 was rewritten" in res.stdout

    # The checkpoints and the .pub removed: an investigator with the trusted key is not fooled,
    # while the log alone passes only as an unsigned chain, said so.
    _sql(copy, "DELETE FROM records WHERE kind = 'checkpoint'",
         "UPDATE records SET seq = (SELECT count(*) FROM records r WHERE r.seq <= records.seq)")
    _rechain(copy, lambda seq, content, prev: content.update(seq=seq))
    res = _verify_cli("--db", copy, "--pubkey", trusted)
    assert res.exit_code == 1 and "no checkpoint in the log" in res.stdout
    res = _verify_cli("--db", copy)
    assert res.exit_code == 0 and "\nunsigned: no checkpoint" in res.stdout


def test_the_key_holder_resigning_a_rewrite_is_caught_by_the_witness(tmp_path):
    db, witness, trusted, signer = _signed_log(tmp_path, 5)

    def resign(seq: int, content: dict, prev: str) -> None:
        _agreeing_answer(seq, content, prev)
        if content["kind"] == "checkpoint":
            content.update(signer.sign(content["count"], prev, content["t_s"]))

    _rechain(db, resign)
    ok, msg = forensic.verify(db, pubkey=trusted)
    assert ok, msg  # signatures by the key's holder prove nothing against them...
    ok, msg = forensic.verify(db, pubkey=trusted, witness=witness)
    assert not ok  # ...the heads a second party kept do
    assert msg.startswith("record 3: not the record the witness saw there"), msg
    assert "line 1" in msg and "rewritten" in msg


# ---- truncation ---------------------------------------------------------------------------


def test_truncation_after_a_checkpoint_is_caught_by_the_witness(tmp_path):
    # 1-3, checkpoint 4, 5-7, checkpoint 8, 9-10, checkpoint 11 (at close)
    db, witness, trusted, _ = _signed_log(tmp_path, 8)
    assert [e["count"] for e in read_witness(witness)] == [3, 7, 10]
    ok, msg = forensic.verify(db, pubkey=trusted, witness=witness)
    assert ok and "witness: the log holds all 3 head(s)" in msg, msg

    _sql(db, "DELETE FROM records WHERE seq = 11")  # the last checkpoint only
    ok, msg = forensic.verify(db, pubkey=trusted)
    assert ok and "not yet signed: records 9-10" in msg, msg
    res = _verify_cli("--db", db, "--pubkey", trusted, "--witness", witness)
    assert res.exit_code == 1
    assert res.stdout.startswith("record 11: missing, and the witness saw a checkpoint there")

    _sql(db, "DELETE FROM records WHERE seq > 4")  # back to the first checkpoint
    ok, msg = forensic.verify(db, pubkey=trusted)
    assert ok and "covered: records 1-4" in msg and "not yet signed" not in msg, msg
    ok, msg = forensic.verify(db, pubkey=trusted, witness=witness)
    assert not ok and msg.startswith(f"witness {witness} line 2: "), msg
    assert "the log ends at record 4" in msg and "cut off" in msg


def test_truncating_the_unsigned_tail_is_reported_as_not_yet_signed(tmp_path):
    # A server killed before its next checkpoint: 1-3, checkpoint 4, then 5-6 unsigned.
    db, witness, trusted, _ = _signed_log(tmp_path, 5, close=False)
    ok, msg = forensic.verify(db, pubkey=trusted, witness=witness)
    assert ok, msg
    assert "covered: records 1-4" in msg and "not yet signed: records 5-6" in msg
    _sql(db, "DELETE FROM records WHERE seq = 6")
    ok, msg = forensic.verify(db, pubkey=trusted, witness=witness)
    assert ok and "not yet signed: record 5," in msg, msg  # undetectable: said, not hidden
    res = _verify_cli("--db", db, "--pubkey", trusted)
    assert res.exit_code == 0 and "not yet signed" in res.stdout


# ---- forged checkpoints and the wrong key -------------------------------------------------


def _append_forged(db: Path, content: dict) -> None:
    conn = sqlite3.connect(db)
    seq, prev = conn.execute("SELECT seq, hash FROM records ORDER BY seq DESC LIMIT 1"
                             ).fetchone()
    content = {**content, "seq": seq + 1}
    body = forensic.canonical(content)
    conn.execute("INSERT INTO records VALUES (?, ?, ?, ?, ?, ?)",
                 (seq + 1, content["t_s"], content["kind"], body, prev,
                  forensic.record_hash(prev, body)))
    conn.commit()
    conn.close()


def test_a_checkpoint_forged_with_another_key_fails(tmp_path):
    db, _, trusted, signer = _signed_log(tmp_path, 5)  # ends with checkpoint 7
    other = _signer(tmp_path / "keys" / "b.key")
    with pytest.raises(ValueError, match="was signed by key"):  # the writer refuses to mix
        ForensicLog(db, signer=other)
    copy = tmp_path / "copy.db"
    for claim in (other.fingerprint, signer.fingerprint):
        shutil.copy(db, copy)
        _append_forged(copy, {"t_s": 1.0, "kind": "question", "question": "q?", "answer": "x"})
        head = forensic.show(copy)[-1]["hash"]
        fields = other.sign(8, head, 2.0)
        if claim != other.fingerprint:  # claims key A, signed by key B
            from whydrive.serve.signing import checkpoint_message

            fields["sig"] = other._key.sign(checkpoint_message(8, head, claim, 2.0)).hex()
            fields["key"] = claim
        _append_forged(copy, {**fields, "kind": "checkpoint"})
        res = _verify_cli("--db", copy, "--pubkey", trusted)
        assert res.exit_code == 1
        want = ("record 9: a checkpoint signed by key " + other.fingerprint
                if claim == other.fingerprint else
                "record 9: the checkpoint's signature does not verify")
        assert res.stdout.startswith(want), res.stdout


def test_a_log_signed_by_key_a_fails_with_the_pubkey_of_key_b(tmp_path):
    db, _, _, a = _signed_log(tmp_path, 4)
    b = Ed25519PrivateKey.generate().public_key()
    (tmp_path / "b.pub").write_text(public_pem(b))
    res = _verify_cli("--db", db, "--pubkey", tmp_path / "b.pub")
    assert res.exit_code == 1
    assert res.stdout.startswith(f"record 4: a checkpoint signed by key {a.fingerprint}, "
                                 f"not by the verifying key {fingerprint(b)}")
    # the raw 64-hex form of a key is taken too, and A's verifies
    raw = tmp_path / "a.hex"
    from cryptography.hazmat.primitives import serialization

    raw.write_text(a.public.public_bytes(serialization.Encoding.Raw,
                                         serialization.PublicFormat.Raw).hex() + "\n")
    assert _verify_cli("--db", db, "--pubkey", raw).exit_code == 0


# ---- old logs, bad inputs, show -----------------------------------------------------------


def test_an_old_unsigned_log_verifies_as_a_chain_with_the_unsigned_note(tmp_path):
    db = tmp_path / "old.db"
    log = ForensicLog(db)
    _records(log, 3)
    log.close()
    assert not pub_path(db).exists()
    res = _verify_cli("--db", db)
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert lines[0].startswith("3 records (0 of them checkpoints), chain intact")
    assert lines[1].startswith("unsigned: no checkpoint in the log")
    # a later signing server signs the old records over
    signer = _signer(tmp_path / "k.key")
    log = ForensicLog(db, signer=signer, checkpoint_every=100)
    log.close()
    ok, msg = forensic.verify(db)
    assert ok and "covered: records 1-4" in msg, msg


def test_verify_bad_inputs_exit_2(tmp_path):
    db, witness, trusted, _ = _signed_log(tmp_path, 4)
    cases = [
        (["--pubkey", tmp_path / "absent.pub"], ("--pubkey", "absent.pub", "no such file")),
        (["--pubkey", tmp_path / "keys" / "a.key"], ("a.key", "a private key")),
        (["--pubkey", db], ("forensic.db", "not a public key")),
        (["--witness", db], ("--witness", "forensic.db", "UTF-8")),
        (["--witness", trusted], ("trusted.pub:1", "not valid JSON")),
    ]
    pub_path(db).unlink()  # checkpoints, and no key beside the log to check them with
    cases.append(([], ("forensic.db.pub is missing", "--pubkey")))
    for args, names in cases:
        res = _verify_cli("--db", db, *args)
        assert res.exit_code == 2, (args, res.output)
        assert res.stdout == "" and len(res.stderr.splitlines()) == 1, res.stderr
        assert all(n in res.stderr for n in names), (names, res.stderr)


def test_show_prints_a_table_and_json_lines(tmp_path):
    db, _, _, _ = _signed_log(tmp_path, 4)
    res = runner.invoke(app, ["log", "show", "--db", str(db)])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert lines[0].split() == ["seq", "time", "kind", "action", "question", "answer", "p",
                                "agree"]
    assert len(lines) == 1 + 6 and "2023-11-14 22:13:20" in lines[1]
    assert "go_straight" in lines[1] and "0.600" in lines[1] and lines[1].endswith("no")
    assert "checkpoint" in lines[4] and "signs records 1-3" in lines[4]
    res = runner.invoke(app, ["log", "show", "--db", str(db), "--json"])
    recs = [json.loads(x) for x in res.stdout.splitlines()]
    assert recs == forensic.show(db)


def test_the_writer_refuses_what_would_spoil_the_signatures(tmp_path):
    db, witness, _, signer = _signed_log(tmp_path, 4)
    log = ForensicLog(db, signer=signer, checkpoint_every=3, witness=witness)
    with pytest.raises(ValueError, match="reserved for the log's own signed checkpoints"):
        log.append({"t_s": 1.0, "kind": "checkpoint", "count": 1})
    log.close()
    with pytest.raises(ValueError, match="checkpoint_every is 0"):
        ForensicLog(tmp_path / "n.db", signer=signer, checkpoint_every=0)
    with pytest.raises(ValueError, match="needs a signer"):
        ForensicLog(tmp_path / "n.db", witness=tmp_path / "w2.jsonl")
    # another log's witness, and a log whose key is gone, are refused before anything is written
    other = tmp_path / "other.db"
    with pytest.raises(ValueError, match=r"witness.jsonl:1: .*other.db does not hold the head"):
        ForensicLog(other, signer=signer, witness=witness)
    from whydrive.serve.forensic import check_signing

    with pytest.raises(ValueError, match="there is no key at .*gone.key"):
        check_signing(db, None, key_path=tmp_path / "gone.key")
    assert not other.exists()


# ---- the key ------------------------------------------------------------------------------


def test_the_key_file_is_0600_and_a_readable_one_is_refused(tmp_path):
    path = tmp_path / "cfg" / "whydrive" / "k.key"
    key, made = load_or_create_key(path)
    assert made and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    again, made = load_or_create_key(path)
    assert not made and fingerprint(again.public_key()) == fingerprint(key.public_key())
    assert [p.name for p in path.parent.iterdir()] == ["k.key"]  # no temporary left

    path.chmod(0o644)
    with pytest.raises(ValueError, match=r"k.key: the signing key may be read or written by "
                                         r"others \(mode 0644\); expected mode 0600"):
        load_key(path)
    res = runner.invoke(app, ["log", "key", "--key", str(path)])
    assert res.exit_code == 2 and res.stdout == "" and "mode 0644" in res.stderr
    # serve refuses it before loading anything
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    res = runner.invoke(app, ["serve", "--model", str(tmp_path / "m"), "--port", str(port),
                              "--db", str(tmp_path / "new.db"), "--key", str(path)])
    assert res.exit_code == 2 and "k.key" in res.stderr and "mode 0644" in res.stderr
    assert not (tmp_path / "new.db").exists()

    garbage = tmp_path / "garbage.key"
    garbage.write_text("not a key\n")
    garbage.chmod(0o600)
    with pytest.raises(ValueError, match="garbage.key: not a signing key"):
        load_key(garbage)


def test_log_key_prints_the_public_key(tmp_path, monkeypatch):
    path = tmp_path / "k.key"
    db, _, _, signer = _signed_log(tmp_path, 2, key=path)
    res = runner.invoke(app, ["log", "key", "--key", str(path)])
    assert res.exit_code == 0, res.output
    assert res.stdout == public_pem(signer.public) == pub_path(db).read_text()
    assert fingerprint(load_pem_public_key(res.stdout.encode())) == signer.fingerprint
    assert signer.fingerprint in res.stderr
    monkeypatch.setenv(KEY_ENV, str(path))  # the environment names the key too
    assert default_key_path() == path
    assert runner.invoke(app, ["log", "key"]).stdout == res.stdout
    res = runner.invoke(app, ["log", "key", "--key", str(tmp_path / "absent.key")])
    assert res.exit_code == 2 and "absent.key: no signing key there" in res.stderr


# ---- a real dashboard ---------------------------------------------------------------------

CATEGORIES = ("Go_straight", "Turn_left", "Turn_right", "Turn_left_at_junction",
              "Turn_right_at_junction")


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    """A strong checkpoint trained for one epoch on 20 made-up frames (about 15 s): the
    dashboard needs an explainer; what it answers does not matter here."""
    import torch
    from PIL import Image

    from whydrive.dataset.vqa_ad import import_vqa_ad
    from whydrive.vqa.recipes import TrainConfig, config_for
    from whydrive.vqa.train import train_vqa

    ws = tmp_path_factory.mktemp("tiny")
    rows = []
    for c, name in enumerate(CATEGORIES):
        for seg in (1, 2):
            for f in (1, 2):
                img = ws / "frames" / f"{name}_seg{seg}_frame{f}.jpg"
                img.parent.mkdir(exist_ok=True)
                rng = np.random.default_rng(10 * c + 2 * seg + f)
                a = np.clip(np.array((40 * c + 30, 200 - 30 * c, 90))
                            + rng.integers(-20, 20, (64, 96, 3)), 0, 255)
                Image.fromarray(a.astype(np.uint8)).save(img, quality=90)
                rows.append({"Question_ID": len(rows) + 1, "Type": "Causal", "Answer": "x",
                             "Question": f"Why is the car doing {name.lower()}?",
                             "Path": f"C:\\data\\{img.name}"})
    with (ws / "vqa.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    import_vqa_ad(ws / "vqa.csv", ws / "frames", ws / "ds", protocol="neutral", split="train")
    threads = torch.get_num_threads()
    train_vqa(ws / "ds", ws / "model", config_for("strong", input_hw=(64, 96), crop_top=0.0),
              TrainConfig(epochs=1, members=1, min_steps_per_epoch=1), progress=False)
    torch.set_num_threads(threads)
    return ws / "model"


@pytest.mark.slow
def test_serve_signs_every_n_records_and_at_shutdown_and_witnesses_them(tmp_path, tiny_model):
    pytest.importorskip("fastapi")
    from fastapi.testclient import TestClient

    from whydrive.serve.app import create_app

    db, key, witness = tmp_path / "forensic.db", tmp_path / "cfg" / "k.key", tmp_path / "w.jsonl"
    app_ = create_app("expert", tiny_model, "town01", db, width=160, height=120,
                      key_path=key, checkpoint_every=3, witness_out=witness)
    assert not key.exists()  # made when the dashboard starts, not before
    with TestClient(app_) as c:
        deadline = time.monotonic() + 60
        while c.get("/api/state").json().get("frames", 0) < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        for i in range(7):
            r = c.post("/api/ask", json={"question": f"Why is the car doing this, {i}?"})
            assert r.status_code == 200, r.text
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
        running = forensic.show(db)
        assert any(r["kind"] == "checkpoint" for r in running)
    recs = forensic.show(db)
    assert recs[:len(running)] == running and recs[-1]["kind"] == "checkpoint"
    since, checkpoints = 0, []
    for r in recs:
        if r["kind"] == "checkpoint":
            assert r["count"] == r["seq"] - 1 and r["head"] == r["prev_hash"]
            checkpoints.append(r)
            # every 3 records, and the shutdown's after whatever came since
            assert since == 3 or (r is recs[-1] and 1 <= since <= 3), (since, r["seq"])
            since = 0
        else:
            since += 1
    assert len(checkpoints) >= 3  # 7 answers (and any automatic explanations)
    lines = [json.loads(x) for x in witness.read_text().splitlines()]
    assert lines == [{k: r[k] for k in ("count", "head", "key", "sig", "t_s")}
                     for r in checkpoints]
    trusted = tmp_path / "trusted.pub"
    trusted.write_text(runner.invoke(app, ["log", "key", "--key", str(key)]).stdout)
    res = _verify_cli("--db", db, "--pubkey", trusted, "--witness", witness)
    assert res.exit_code == 0, res.stdout
    assert "not yet signed" not in res.stdout
    assert f"all {len(checkpoints)} head(s)" in res.stdout


@pytest.mark.slow
def test_whydrive_serve_signs_at_sigterm(tmp_path, tiny_model):
    """The executable under uvicorn, its key named by the environment: SIGTERM (what a
    service manager sends) runs the shutdown checkpoint, so nothing is left unsigned."""
    import signal
    import subprocess
    import sys
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    db, key, witness = tmp_path / "f.db", tmp_path / "k.key", tmp_path / "w.jsonl"
    exe = Path(sys.executable).with_name("whydrive")
    proc = subprocess.Popen(
        [str(exe), "serve", "--agent", "expert", "--model", str(tiny_model), "--town",
         "town01", "--port", str(port), "--db", str(db), "--checkpoint-every", "2",
         "--witness-out", str(witness)],
        env={**os.environ, KEY_ENV: str(key), "OMP_NUM_THREADS": "1"},
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"{url}/api/state", timeout=2) as r:
                    if "frame_id" in json.loads(r.read()):
                        break
            except OSError:
                time.sleep(0.5)
        for i in range(3):
            req = urllib.request.Request(f"{url}/api/ask", method="POST",
                                         data=json.dumps({"question": f"Why {i}?"}).encode(),
                                         headers={"content-type": "application/json"})
            with urllib.request.urlopen(req, timeout=60) as r:
                assert r.status == 200
    finally:
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=60)[0]
    # uvicorn re-raises the signal once its shutdown (our checkpoint) has run
    assert proc.returncode in (0, -signal.SIGTERM) and "shutdown complete" in out, out
    assert "made the forensic signing key" in out and stat.S_IMODE(key.stat().st_mode) == 0o600
    recs = forensic.show(db)
    assert recs[-1]["kind"] == "checkpoint" and recs[-1]["count"] == len(recs) - 1
    ok, msg = forensic.verify(db, pubkey=pub_path(db), witness=witness)
    assert ok and "not yet signed" not in msg, msg
    assert len(read_witness(witness)) == sum(r["kind"] == "checkpoint" for r in recs) >= 2
