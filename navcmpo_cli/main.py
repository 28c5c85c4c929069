"""Root of the command tree: `navcmpo data|train|eval|export|profile|quickstart|report|reproduce|serve|view`."""

from __future__ import annotations

import typer

import navcmpo
from navcmpo_cli import common
from navcmpo_cli.data import app as data_app
from navcmpo_cli.evaluate import eval_command, profile_command
from navcmpo_cli.export import export_command
from navcmpo_cli.quickstart import quickstart_command, report_command
from navcmpo_cli.reproduce import reproduce_command
from navcmpo_cli.serve import serve_command
from navcmpo_cli.train import app as train_app
from navcmpo_cli.view import view_command

app = typer.Typer(
    name="navcmpo",
    help="NavCMPO toolkit: build navigation data, train MeanFlow navigation policies and baselines, benchmark them.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"navcmpo {navcmpo.__version__}")
        raise typer.Exit(0)


@app.callback()
def main(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors."),
) -> None:
    common.STATE["debug"] = debug


app.add_typer(data_app, name="data")
app.add_typer(train_app, name="train")
app.command("eval")(eval_command)
app.command("export")(export_command)
app.command("profile")(profile_command)
app.command("quickstart")(quickstart_command)
app.command("report")(report_command)
app.command("reproduce")(reproduce_command)
app.command("serve")(serve_command)
app.command("view")(view_command)

if __name__ == "__main__":
    app()
