"""The demo's closing act (issue 17): an untrained model is reported in red with exit status 1, bad paths exit 2.

The healthy path (a trained `tiny` beats the constant) runs in the learning check, on the model it trains.
"""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from kbr.curate.cli import app as curate_app
from kbr.eval import demo_trained
from kbr.eval.synth.corridor import write_fixture
from kbr.train.trainer import fit
from tests.helpers import tiny_cfg


@pytest.fixture(scope="module")
def untrained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("demo_trained")
    manifest, _ = write_fixture(tmp / "videos", n_frames=120)
    r = CliRunner().invoke(curate_app, ["all", str(manifest), "--root", str(tmp / "data"), "--trim-s", "0",
                                        "--keep", "50", "--every", "50", "--split-gap", "5"])
    assert r.exit_code == 0, r.output
    # lr 1e-12: the weights stay at their initialisation, a nearly constant prediction
    fit(tiny_cfg(**{"optim.lr": 1e-12}), [tmp / "data" / "corridor"], tmp / "run", device="cpu", max_steps=1,
        progress=False)
    return tmp


def test_an_untrained_model_is_reported_in_red_and_fails(untrained, capsys):
    with pytest.raises(SystemExit) as e:
        demo_trained.main([str(untrained / "out"), "--data", str(untrained / "data" / "corridor"),
                           "--run", str(untrained / "run")])
    assert e.value.code == 1
    out = capsys.readouterr().out
    assert "does NOT beat a constant depth" in out and "| tiny |" in out and "| constant * |" in out
    assert (untrained / "out" / "panel.png").stat().st_size > 0
    res = demo_trained.run(untrained / "out2", untrained / "data" / "corridor", untrained / "run")
    assert not res["beats_constant"] and res["trained"] > demo_trained.LEARNED * res["constant"]


def test_missing_inputs_are_one_line_errors(untrained, tmp_path, capsys):
    for args in (["--data", str(tmp_path / "nope"), "--run", str(untrained / "run")],
                 ["--data", str(untrained / "data" / "corridor"), "--run", str(tmp_path / "norun")]):
        with pytest.raises(SystemExit) as e:
            demo_trained.main([str(tmp_path / "out"), *args])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and len(err.splitlines()) == 1 and "Traceback" not in err
