from kbr.curate.cli import app

app(prog_name="python -m kbr.curate")
