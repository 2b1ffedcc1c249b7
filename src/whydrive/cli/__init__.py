"""`whydrive <stage> <verb>`: parse, check the inputs, call one stage function, print.

Every bad input is refused before work starts with one line on stderr, `error: <sentence
naming the file or flag and what was expected>`, and exit status 2; a refused command
leaves no new output directory behind and changes nothing already written. Checks of
things that are loaded (towns, drives, datasets, checkpoints, logs, images) live in the
library functions that load them, which raise ValueError; this package turns that into the
line. Heavy stages are imported inside their commands, so `whydrive --help` stays fast.
"""

# Each command module registers its commands on `app` as it is imported.
from whydrive.cli import (  # noqa: F401
    bench,
    demo,
    drivers,
    drives,
    serve,
    town,
    vqa,
    vqa_ask,
    vqa_evaluate,
)
from whydrive.cli.app import app

__all__ = ["app"]
