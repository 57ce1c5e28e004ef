from kbr.eval.cli import app

app()
