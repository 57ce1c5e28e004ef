"""The root `kbr` command: its groups, and curating on an install without the training stack."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)


def test_groups_are_mounted():
    res = run("import sys; sys.argv = ['kbr', '--help']; import kbr.cli; kbr.cli.main()")
    assert res.returncode == 0 and all(g in res.stdout for g in ("curate", "train", "eval"))


def test_curate_works_without_torch_and_train_says_what_to_install():
    hide = "import sys; sys.modules['torch'] = None; sys.modules['timm'] = None; sys.modules['kornia'] = None; "
    res = run(hide + "sys.argv = ['kbr', 'curate', 'validate', 'manifests/slowtv.csv']; import kbr.cli; kbr.cli.main()")
    assert res.returncode == 0, res.stderr
    assert "40 rows ok" in res.stdout


def test_a_group_without_its_extra_explains_itself():
    import typer
    from typer.testing import CliRunner

    import kbr.cli

    app = typer.Typer()
    app.command("train", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})(
        kbr.cli._missing("train", "torch"))
    app.command("other")(lambda: None)  # two commands, so `train` is a sub-command as under `kbr`
    res = CliRunner().invoke(app, ["train", "fit", "--config", "tiny"])
    assert res.exit_code == 2
    assert "`kbr train` needs the 'train' extra (missing module 'torch')" in res.output
