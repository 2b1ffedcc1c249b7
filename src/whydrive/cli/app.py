"""The command tree: `app` and its sub-commands' groups, and usage errors as one line."""

from __future__ import annotations

import sys
from typing import Any

import typer
from typer.core import TyperGroup

try:  # typer >= 0.20 vendors click; older ones use it
    from typer._click import exceptions as _click_errors
except ImportError:  # pragma: no cover
    from click import exceptions as _click_errors

from whydrive.cli.checks import _error_line


class _OneLineErrors(TyperGroup):
    """Usage errors (a missing option, a value of the wrong type, an unknown option) as the
    same one line as every other bad input, instead of click's usage box."""

    def main(self, args: Any = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _click_errors.NoArgsIsHelpError:
            # `whydrive town` alone: the help, shown as typer shows it (no side effects).
            return super().main(args, prog_name, complete_var, standalone_mode=True, **extra)
        except _click_errors.UsageError as e:
            see = f" (see '{e.ctx.command_path} --help')" if e.ctx is not None else ""
            _error_line(f"{e.format_message()}{see}")
            sys.exit(e.exit_code)
        except _click_errors.ClickException as e:
            _error_line(e.format_message())
            sys.exit(e.exit_code)
        except typer.Abort:
            typer.echo("Aborted!", err=True)
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(no_args_is_help=True, add_completion=False, cls=_OneLineErrors,
                  help="whydrive: explain what a self-driving car does and why.")
town_app = typer.Typer(no_args_is_help=True, help="Towns: show, view, export, stats.")
driver_app = typer.Typer(no_args_is_help=True, help="Drivers: evaluate the expert or the agent.")
agent_app = typer.Typer(no_args_is_help=True, help="The DDPG agent: train.")
bench_app = typer.Typer(no_args_is_help=True, help="Measured figures, printed as JSON.")
vqa_app = typer.Typer(no_args_is_help=True, help="VQA: train, evaluate, ask.")
log_app = typer.Typer(no_args_is_help=True,
                      help="The forensic log: show, verify, export, key.")
dataset_app = typer.Typer(no_args_is_help=True, help="Datasets: build from drives, import VQA-AD.")
app.add_typer(town_app, name="town")
app.add_typer(driver_app, name="driver")
app.add_typer(agent_app, name="agent")
app.add_typer(bench_app, name="bench")
app.add_typer(dataset_app, name="dataset")
app.add_typer(vqa_app, name="vqa")
app.add_typer(log_app, name="log")

TOWN_HELP = "town01, town02, a town .json file, or generated:SEED[:COLSxROWS]"
