"""`CurateConfig` holds a config built from Python to the rules the CLI applies (issue 11: the config
validates itself): each bad value raises one `ConfigError` line naming the option."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from kbr.curate.config import ConfigError, CurateConfig
from kbr.curate.intrinsics.plan import IntrinsicsParams
from kbr.curate.shots.detect import DetectParams, Thresholds


def test_defaults_are_valid(tmp_path):
    cfg = CurateConfig(root=tmp_path)
    assert replace(cfg, jobs=4, val_frac=1.0, split_gap=0, jpeg_quality=100).jobs == 4


@pytest.mark.parametrize("over, option", [
    ({"jobs": 0}, "--jobs"), ({"keep": 0}, "--keep"), ({"val_frac": 5.0}, "--val-frac"),
    ({"val_frac": -0.1}, "--val-frac"), ({"split_gap": -3}, "--split-gap"), ({"jpeg_quality": 500}, "--jpeg-quality"),
    ({"shot_train_frac": -1.0}, "--shot-train-frac"), ({"worker_retries": -1}, "--worker-retries"),
    ({"thresholds": Thresholds(min_shot_s=math.inf)}, "--min-shot-s"),
    ({"thresholds": Thresholds(zoom_ratio=1.5)}, "--zoom-ratio"),
    ({"detect": DetectParams(detect_width=8)}, "--detect-width"),
    ({"detect": DetectParams(threshold=math.nan)}, "--threshold"),
    ({"intrinsics": IntrinsicsParams(n_frames=3)}, "--colmap-frames"),
    ({"trim_start_s": -1.0}, "--trim-start-s"), ({"keep": 300}, "--keep"),
])
def test_out_of_range_is_one_line_naming_the_option(tmp_path, over, option):
    with pytest.raises(ConfigError) as e:
        CurateConfig(root=tmp_path, **over)
    msg = str(e.value)
    assert msg.startswith(option + " ") and "\n" not in msg, msg


def test_a_string_where_a_number_belongs(tmp_path):
    with pytest.raises(ConfigError, match=r"^--jobs '2': must be a finite number$"):
        CurateConfig(root=tmp_path, jobs="2")


def test_cli_options_take_their_bounds_from_the_config_table():
    # One table for the CLI's ranges and CurateConfig's checks: a bound written into an option by hand drifts.
    import typer

    from kbr.curate.cli import app
    from kbr.curate.config import _RANGES

    params = {}
    for command in typer.main.get_command(app).commands.values():
        params.update({o: p for p in command.params for o in p.opts if o.startswith("--")})
    checked = 0
    for option, _, lo, hi in _RANGES:
        if not option.startswith("--"):
            continue
        cb = params[option].callback  # the range is checked there, in one line (not typer's min/max box)

        def check(value, cb=cb, p=params[option]):  # (typer may wrap it as click's callback(ctx, param, value))
            return cb(None, p, value) if cb.__code__.co_argcount == 3 else cb(value)
        assert check(lo) == lo and (hi is None or check(hi) == hi), option
        for outside in (lo - 1, None if hi is None else hi + 1):
            if outside is not None:
                with pytest.raises(typer.Exit):
                    check(outside)
        checked += 1
    assert checked == 16
