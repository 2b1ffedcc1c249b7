"""`whydrive serve` and `whydrive log`: the dashboard and the forensic log."""

from __future__ import annotations

import json
import re
from pathlib import Path

import typer

from whydrive.cli.app import TOWN_HELP, app, log_app
from whydrive.cli.checks import (
    _at_least,
    _choice,
    _default_agent,
    _fail,
    _out_file,
    _removed_on_failure,
    _torch_setup,
    _vqa_dir,
    _within,
)

KEY_DEFAULT_HELP = "$WHYDRIVE_FORENSIC_KEY, else ~/.config/whydrive/forensic_ed25519.key"


@app.command("serve")
def serve_cmd(agent: str = typer.Option(None, "--agent", show_default="models/agent-town01; "
                                        "in traffic models/agent-traffic",
                                        help="agent checkpoint dir, or 'expert'"),
              model: Path = typer.Option(None, "--model", show_default="models/vqa-town01",
                                         help="VQA checkpoint dir (default: the committed "
                                              "explainer; with --traffic the committed scene "
                                              "explainer, models/vqa-scene-town01)"),
              town: str = typer.Option("town02", "--town", help=TOWN_HELP),
              host: str = typer.Option("127.0.0.1", "--host"),
              port: int = typer.Option(8000, "--port"),
              db: Path = typer.Option(Path("forensic.db"), "--db"),
              drive: Path = typer.Option(None, "--drive", help="a recorded drive to replay"),
              key: Path = typer.Option(None, "--key", show_default=KEY_DEFAULT_HELP,
                                       help="the log's Ed25519 signing key (made on first "
                                            "start, mode 0600)"),
              checkpoint_every: int = typer.Option(100, "--checkpoint-every",
                                                   help="sign the log every N records (and "
                                                        "at shutdown)"),
              witness_out: Path = typer.Option(None, "--witness-out",
                                               help="append each signed head to this file "
                                                    "(keep it on another machine or disk)"),
              traffic: str = typer.Option("none", "--traffic",
                                          help="none, light or busy: lights, cars and "
                                               "pedestrians in the live drive (ask a scene "
                                               "model about them)"),
              far_signals: bool = typer.Option(None, "--far-signals/--no-far-signals",
                                               show_default="as the model's drives",
                                               help="each light also has a head across its "
                                                    "junction, seen from the stop line; by "
                                                    "default, in traffic, as in the drives "
                                                    "the scene model learnt from")
              ) -> None:
    """The passenger dashboard: live view, questions and answers, signed forensic log."""
    _within("--port", port, 1, 65535)
    _choice("--traffic", traffic, ("none", "light", "busy"))
    if far_signals and traffic == "none":
        _fail("--far-signals with --traffic none; expected --traffic light or busy (the far "
              "heads are the traffic lights')")
    _out_file("--db", db)
    _at_least("--checkpoint-every", checkpoint_every, 1)
    if key is not None and key.is_dir():
        _fail(f"--key {key}: is a directory; expected the signing key file")
    if witness_out is not None:
        _out_file("--witness-out", witness_out)
        if witness_out.exists() and db.exists() and witness_out.resolve() == db.resolve():
            _fail(f"--witness-out {witness_out} is the --db itself; expected another file")
    if drive is not None:
        from whydrive.drivelog.reader import DriveLog

        try:
            DriveLog(drive)
        except ValueError as e:
            _fail(f"--drive: {e}")
    model = _vqa_dir(model, scene=traffic != "none")
    _torch_setup()
    from whydrive.serve.app import serve

    try:
        # Port, log and town are checked first (cheap), then the models as they load.
        serve(agent or str(_default_agent(traffic)), model, town, host=host, port=port, db=db,
              drive=drive, key=key, checkpoint_every=checkpoint_every, witness=witness_out,
              traffic=traffic, far_signals=far_signals)
    except ValueError as e:
        _fail(f"--port: {e}" if str(e).startswith(("port ", "host ")) else str(e))


def _time(v: str | None, flag: str) -> float | None:
    if v is None:
        return None
    try:
        return float(v)
    except ValueError:
        from datetime import datetime

        try:
            return datetime.fromisoformat(v).timestamp()
        except ValueError:
            _fail(f"{flag} is {v!r}, expected unix seconds or an ISO time such as "
                  f"2024-05-01T12:00:00")


def _forensic_log(db: Path) -> None:
    from whydrive.serve.forensic import check_log

    try:
        check_log(db)
    except ValueError as e:
        _fail(f"--db {e}")


@log_app.command("show")
def log_show(db: Path = typer.Option(..., "--db"),
             t_from: str = typer.Option(None, "--from", help="unix seconds or ISO time"),
             t_to: str = typer.Option(None, "--to"),
             as_json: bool = typer.Option(False, "--json",
                                          help="every field, one JSON object a line")) -> None:
    """Records between two times: a table (time in UTC), or JSON lines with --json."""
    from whydrive.serve.forensic import show, table

    lo, hi = _time(t_from, "--from"), _time(t_to, "--to")
    _forensic_log(db)
    try:
        records = show(db, lo, hi)
    except ValueError as e:
        _fail(str(e))
    for line in ([json.dumps(rec) for rec in records] if as_json else table(records)):
        typer.echo(line)


@log_app.command("verify")
def log_verify(db: Path = typer.Option(..., "--db"),
               head: str = typer.Option(None, "--head", help="expected newest hash"),
               pubkey: Path = typer.Option(None, "--pubkey", show_default="<db>.pub",
                                           help="the public key to check signatures with: "
                                                "a copy you trust (`whydrive log key`)"),
               witness: Path = typer.Option(None, "--witness",
                                            help="the signed heads `serve --witness-out` "
                                                 "wrote")) -> None:
    """Check the hash chain and every checkpoint's signature (and the witness's heads); exit
    1 naming the first bad record or checkpoint, 2 for bad input."""
    from whydrive.serve.forensic import verify
    from whydrive.serve.signing import load_public_key, read_witness

    if head is not None and not re.fullmatch(r"[0-9a-f]{64}", head):
        _fail(f"--head is {head!r}, expected a record hash: 64 hexadecimal digits (lower "
              f"case), as `whydrive log verify` prints")
    for flag, path, check in (("--pubkey", pubkey, load_public_key),
                              ("--witness", witness, read_witness)):
        if path is not None:
            try:
                check(path)
            except ValueError as e:
                _fail(f"{flag} {e}")
    _forensic_log(db)
    try:
        ok, message = verify(db, expect_head=head, pubkey=pubkey, witness=witness)
    except ValueError as e:  # checkpoints, and no key to check them with
        _fail(str(e))
    typer.echo(message)
    if not ok:
        raise typer.Exit(1)


@log_app.command("key")
def log_key(key: Path = typer.Option(None, "--key", show_default=KEY_DEFAULT_HELP,
                                     help="the signing key `whydrive serve` uses")) -> None:
    """Print the public key (PEM) that verifies the logs this installation signs; keep a copy
    where whoever will verify a log can trust it."""
    from whydrive.serve.signing import default_key_path, fingerprint, load_key, public_pem

    path = key if key is not None else default_key_path()
    try:
        public = load_key(path).public_key()
    except ValueError as e:
        _fail(f"--key {e}")
    typer.echo(public_pem(public), nl=False)
    typer.echo(f"note: fingerprint {fingerprint(public)} (as `whydrive log verify` prints it)",
               err=True)


@log_app.command("export")
def log_export(db: Path = typer.Option(..., "--db"),
               fmt: str = typer.Option("jsonl", "--format", help="csv or jsonl"),
               out: Path = typer.Option(..., "--out")) -> None:
    """Export every record."""
    from whydrive.serve.forensic import EXPORT_FORMATS, export

    _choice("--format", fmt, EXPORT_FORMATS)
    _out_file("--out", out)
    if out.exists() and out.resolve() == db.resolve():
        _fail(f"--out {out} is the --db itself; expected another file")
    _forensic_log(db)
    with _removed_on_failure(out):
        try:
            n = export(db, fmt, out)
        except ValueError as e:
            _fail(str(e))
    typer.echo(f"wrote {n} records to {out}")
