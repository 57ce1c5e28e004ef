"""The ``kbr`` console entry point: mounts ``kbr curate``, ``kbr train`` and ``kbr eval``.

Each package's ``cli`` module keeps its heavy imports inside the commands. When a package's optional
dependencies are not installed (say, curating without torch), its group is still listed and explains
which extra to install, so the other groups keep working.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(help="kbr: curate SlowTV/CribsTV, train KBR-style depth models, evaluate them zero-shot.",
                  no_args_is_help=True, add_completion=False)

GROUPS = (("curate", "build datasets from manifests"), ("train", "train depth models"),
          ("eval", "score models zero-shot"))


def _missing(name: str, module: str):
    """A stand-in command for a package whose optional dependencies are missing: takes any arguments."""

    def explain(args: list[str] | None = typer.Argument(None, hidden=True)) -> None:
        typer.echo(f"error: `kbr {name}` needs the '{name}' extra (missing module {module!r}): "
                   f"pip install -c constraints.txt -e '.[{name}]'", err=True)
        raise typer.Exit(2)

    return explain


for _name, _help in GROUPS:
    try:
        _sub = importlib.import_module(f"kbr.{_name}.cli").app
    except ModuleNotFoundError as e:
        if e.name in (f"kbr.{_name}.cli", f"kbr.{_name}"):
            continue  # the package has no CLI (yet)
        if (e.name or "").split(".")[0] == "kbr":
            raise  # our own bug, not a missing extra
        app.command(_name, help=f"{_help} (not installed)", context_settings={
            "allow_extra_args": True, "ignore_unknown_options": True})(_missing(_name, e.name or "?"))
        continue
    app.add_typer(_sub, name=_name, help=_help)


def main() -> None:
    """Run the ``kbr`` command line."""
    app()

