"""The ``kbr`` console entry point: mounts ``kbr curate``, ``kbr train`` and ``kbr eval``.

Each group's ``cli`` module is imported when the group is used (`_Groups`): ``kbr curate all`` does not
import the training and evaluation commands (typer builds every command of an imported group, about
0.1 s of start-up for the other two; bench/extract.py). Each package's ``cli`` module keeps its heavy
imports inside the commands. When a package's optional dependencies are not installed (say, curating
without torch), its group is still listed and explains which extra to install, so the other groups keep
working.
"""

from __future__ import annotations

import gc
import importlib

import typer
from typer.core import TyperGroup

GROUPS = {"curate": "build datasets from manifests", "train": "train depth models",
          "eval": "score models zero-shot"}


def _missing(name: str, module: str):
    """A stand-in command for a package whose optional dependencies are missing: takes any arguments."""

    def explain(args: list[str] | None = typer.Argument(None, hidden=True)) -> None:
        typer.echo(f"error: `kbr {name}` needs the '{name}' extra (missing module {module!r}): "
                   f"pip install -c constraints.txt -e '.[{name}]'", err=True)
        raise typer.Exit(2)

    return explain


def _load(name: str):
    """The click command of group `name` (its package's typer app, or `_missing`'s stand-in); None without one."""
    holder = typer.Typer(add_completion=False)  # typer's own conversion, as `add_typer` under the root did
    try:
        sub = importlib.import_module(f"kbr.{name}.cli").app
    except ModuleNotFoundError as e:
        if e.name in (f"kbr.{name}.cli", f"kbr.{name}"):
            return None  # the package has no CLI (yet)
        if (e.name or "").split(".")[0] == "kbr":
            raise  # our own bug, not a missing extra
        holder.command(name, help=f"{GROUPS[name]} (not installed)", context_settings={
            "allow_extra_args": True, "ignore_unknown_options": True})(_missing(name, e.name or "?"))
        return typer.main.get_command(holder)  # (one command: typer gives it as it is)
    holder.add_typer(sub, name=name, help=GROUPS[name])
    return typer.main.get_command(holder).commands[name]


class _Groups(TyperGroup):
    """The root group: lists `GROUPS` and imports a group's CLI only when that group is looked up."""

    def list_commands(self, ctx) -> list[str]:
        return [n for n in GROUPS if self.get_command(ctx, n) is not None]  # (help and completion: imports all)

    def get_command(self, ctx, cmd_name: str):
        if cmd_name not in self.commands and cmd_name in GROUPS:
            if (cmd := _load(cmd_name)) is not None:
                self.commands[cmd_name] = cmd
        return self.commands.get(cmd_name)


app = typer.Typer(cls=_Groups, help="kbr: curate SlowTV/CribsTV, train KBR-style depth models, evaluate them "
                  "zero-shot.", no_args_is_help=True, add_completion=False)


@app.callback()
def _root() -> None:  # (a callback, so that typer makes the root a group before any group is loaded)
    pass


def main() -> None:
    """Run the ``kbr`` command line.

    When the command is done, every object still tracked by the garbage collector is frozen
    (`gc.freeze`), so the interpreter's collections at exit skip them: with numpy, PyAV, pyarrow,
    pydantic and rich loaded that saves 60-90 ms of a short ``kbr curate all`` (bench/extract.py).
    ``atexit`` handlers (logging, multiprocessing, Ray, ``weakref.finalize``) still run, threads are
    still joined and objects outside reference cycles are still freed; what no longer runs at exit is
    the ``__del__`` of an object in a cycle. kbr does not rely on one: the commands close their files
    and writers themselves (context managers, ``contextlib.closing``, ``pq.write_table``).
    """
    try:
        app()
    finally:
        gc.freeze()
