"""The ``kbr`` console entry point: mounts ``kbr curate`` (and ``train``/``eval`` once they exist)."""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(help="kbr: curate SlowTV/CribsTV, train KBR-style depth models, evaluate them zero-shot.",
                  no_args_is_help=True, add_completion=False)

for _name, _help in (("curate", "build datasets from manifests"), ("train", "train depth models"),
                     ("eval", "score models zero-shot")):
    try:  # each package's cli module keeps its heavy imports inside the commands
        app.add_typer(importlib.import_module(f"{_name}.cli").app, name=_name, help=_help)
    except ModuleNotFoundError as e:
        if e.name not in (f"{_name}.cli", _name):
            raise


def main() -> None:
    app()


if __name__ == "__main__":
    main()
