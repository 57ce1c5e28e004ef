from curate.cli import app

app(prog_name="python -m curate")
