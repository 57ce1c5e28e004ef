"""`kbr curate all --help` reads as a user needs it (issue 18, item 9): the stage flow is not eaten by Rich
markup, the Ray extra is named as pip needs it, every trim option has help and --val-frac says what it is."""

from __future__ import annotations

import re

from typer.testing import CliRunner

from kbr.curate.cli import app


def test_curate_all_help():
    r = CliRunner().invoke(app, ["all", "--help"], env={"COLUMNS": "220", "NO_COLOR": "1", "TERM": "dumb"})
    assert r.exit_code == 0, r.output
    text = re.sub(r"\s+", " ", re.sub(r"[│╭╮╰╯─]", " ", r.output))
    assert "Download -> shots (CribsTV) -> frames -> intrinsics (with --colmap) -> index" in text
    assert "->  ->" not in text
    assert "kbr[ray]" in text
    for option in ("--trim-s", "--trim-start-s", "--trim-end-s"):
        m = re.search(re.escape(option) + r" <float> (\S+ \S+)", text)
        assert m and m.group(1).startswith("SlowTV: trim"), (option, m and m.group(1))
    assert "share of each video's kept frames on the train side" in text
