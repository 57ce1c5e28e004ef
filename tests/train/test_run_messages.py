"""What a run prints: each validation loss when it is computed, ``resumed from RUN/last.pt at step N`` on a resume,
a summary without an empty header row that says when there is no best yet, and ``samples/s`` everywhere."""

from pathlib import Path

from typer.testing import CliRunner

from kbr.train.runlog import RunLog
from kbr.train.trainer import fit
from tests.helpers import tiny_cfg


def test_validation_is_printed_and_a_resume_says_where_it_starts(mini, tmp_path, capsys):
    run = tmp_path / "run"
    fit(tiny_cfg(), [mini], run, device="cpu", max_steps=4, progress=False)
    out = capsys.readouterr().out
    (line,) = [x for x in out.splitlines() if x.startswith("validation at step ")]
    assert line.startswith("validation at step 4 (epoch 1/6): val_loss ") and " (mini " in line
    assert line.endswith(f"; the best so far: saved {run / 'best.pt'}"), line
    assert "resumed" not in out
    fit(tiny_cfg(), [mini], run, device="cpu", max_steps=5, progress=False)
    out = capsys.readouterr().out
    assert f"resumed from {run / 'last.pt'} at step 4 (epoch 1/6)" in out.splitlines()
    assert "validation at step" not in out  # step 5 is no validation point


def _summary_lines(output: str) -> list[str]:
    lines = output.splitlines()
    top = next(i for i, x in enumerate(lines) if x.lstrip().startswith(("┏", "┌", "╭")))
    return lines[top:]


def test_the_summary_has_no_empty_header_and_says_there_is_no_best_yet(mini, tmp_path):
    from kbr.train.cli import app

    r = CliRunner().invoke(app, ["fit", "--config", "tiny", "--data", str(mini), "--out", str(tmp_path / "c"),
                                 "--max-steps", "1", "--device", "cpu", "--no-progress", "--set", "data.workers=0",
                                 "--set", "data.size=[48, 64]", "--set", "data.batch_size=2",
                                 "--set", "data.n_per_epoch={default: 8}"])
    assert r.exit_code == 0, r.output
    table = _summary_lines(r.output)
    assert "steps" in table[1], table  # the first row is data, not an empty header
    (best,) = [x for x in table if " best " in x]
    assert "inf" not in best and "none yet (the first validation is at step 4)" in best, best
    assert "samples/s" in r.output and "samples_per_s" not in "\n".join(table)


def test_the_bar_and_the_lines_say_samples_per_second():
    log = RunLog(None, total=24, done=4, progress=True, epochs=6, terminal=True)
    log.step({"step": 5, "epoch": 2, "loss": 0.1, "samples_per_s": 1.0}, every=10)
    info = log.bar.tasks[0].fields["info"]
    log.close()
    assert info.endswith("1.0 samples/s") and "img/s" not in info
    lines = RunLog(None, total=24, done=4, progress=True, epochs=6, terminal=False)
    assert ", 1.0 samples/s, " in lines.progress_line({"step": 5, "epoch": 2, "loss": 0.1, "samples_per_s": 1.0})


def test_a_run_stopped_before_its_first_validation_says_so(mini, tmp_path, capsys):
    s = fit(tiny_cfg(), [mini], Path(tmp_path / "r"), device="cpu", max_steps=1, progress=False)
    out = capsys.readouterr().out
    assert s["best_step"] is None and s["next_validation"] == 4
    assert any(x.startswith("this run: steps 1..1; validation and best.pt at each epoch's end (the first at step 4, "
                            "after this run stops at step 1: it writes last.pt only)") for x in out.splitlines()), out
