"""One installed package, `kbr`: the wheel holds only `kbr/`, and docs/api.md's snippets run from a user's folder.

The folders curate/, train/ and eval/ install as kbr.curate, kbr.train and kbr.eval (pyproject.toml's package-dir).
A user's own train.py, eval.py or curate.py beside their script must not shadow them: each snippet of docs/api.md
runs as a script in a folder that holds all three (each exits with an error when imported).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.helpers import make_dataset, tiny_cfg

REPO = Path(__file__).resolve().parents[1]
FOLDERS = {"kbr": "kbr", "curate": "kbr/curate", "train": "kbr/train", "eval": "kbr/eval"}
SHADOW = 'raise SystemExit("the user\'s own {name}.py was imported instead of kbr.{name}")\n'


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["HF_HUB_OFFLINE"] = "1"
    return env


def _source_copy(dest: Path) -> Path:
    """What the wheel is built from: a copy of the checkout, so that setuptools' build/ and egg-info land in a
    scratch folder (never in the checkout, where a stale build/lib would also leak removed modules into a wheel)."""
    skip = {".git", ".venv", "build", "data", "demo", "runs", ".pytest_cache", ".ruff_cache"}
    for item in REPO.iterdir():
        if item.name in skip or item.name.endswith(".egg-info"):
            continue
        if item.is_dir():
            shutil.copytree(item, dest / item.name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        else:
            shutil.copy2(item, dest / item.name)
    return dest


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> list[str]:
    out = tmp_path_factory.mktemp("wheel")
    src = _source_copy(tmp_path_factory.mktemp("src"))
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                          str(out), str(src)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    (whl,) = out.glob("kbr-*.whl")
    return zipfile.ZipFile(whl).namelist()


def test_the_wheel_installs_kbr_alone(wheel):
    assert {n.split("/")[0] for n in wheel} == {"kbr", next(n.split("/")[0] for n in wheel if ".dist-info" in n)}


def test_the_wheel_holds_every_module_and_config(wheel):
    expected = {f"{FOLDERS[p.relative_to(REPO).parts[0]]}/{'/'.join(p.relative_to(REPO).parts[1:])}"
                for folder in FOLDERS for p in (REPO / folder).rglob("*")
                if p.suffix in (".py", ".yaml") and "__pycache__" not in p.parts}
    missing = sorted(expected - set(wheel))
    assert not missing, f"not in the wheel (add the package to pyproject.toml's packages): {missing}"
    assert any(n.endswith("kbr/train/configs/kbr.yaml") for n in wheel)


def test_no_top_level_curate_train_or_eval_is_importable_from_elsewhere(tmp_path):
    code = ("import importlib.util as u; import kbr.train, kbr.eval, kbr.curate; "
            "print([m for m in ('curate', 'train', 'eval') if u.find_spec(m)])")
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, env=_env(),
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


def snippets(path: Path = REPO / "docs" / "api.md") -> list[str]:
    """The ```python blocks of a Markdown file, in order."""
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.M | re.S)


@pytest.fixture(scope="module")
def user_folder(tmp_path_factory) -> Path:
    """A folder as docs/api.md describes it, with the user's own train.py, eval.py and curate.py."""
    from kbr.eval.synth.planes import render_scene
    from kbr.eval.targets import save_targets
    from kbr.train.trainer import fit

    home = tmp_path_factory.mktemp("user")
    for name in ("train", "eval", "curate"):
        (home / f"{name}.py").write_text(SHADOW.format(name=name))
    data = make_dataset(home / "data", "corridor")
    fit(tiny_cfg(), [data], home / "runs" / "tiny", device="cpu", max_steps=4, progress=False)  # 1 epoch: best.pt
    images, depth, K = render_scene(3, (48, 64), seed=5)
    (home / "my_images").mkdir()
    paths = []
    for i, img in enumerate(images):
        paths.append(home / "my_images" / f"img{i}.png")
        Image.fromarray(img).save(paths[-1])
    save_targets(home / "targets.npz", depth.astype(np.float32), K, images=paths)
    return home


def test_the_api_page_has_its_four_snippets():
    assert len(snippets()) == 4


def test_every_api_snippet_runs_beside_a_users_train_py(user_folder):
    assert (user_folder / "runs" / "tiny" / "best.pt").is_file()
    for i, code in enumerate(snippets()):
        script = user_folder / f"snippet{i}.py"
        script.write_text(code)
        res = subprocess.run([sys.executable, script.name], cwd=user_folder, capture_output=True, text=True,
                             env=_env(), timeout=300)
        assert res.returncode == 0, f"docs/api.md snippet {i + 1}:\n{code}\n{res.stderr[-3000:]}"
        assert res.stdout.strip(), f"snippet {i + 1} printed nothing"
    assert len(list((user_folder / "my_disparity").glob("*.npy"))) == 3
    assert (user_folder / "results" / "tiny.json").is_file()


def test_a_users_train_py_does_shadow_a_bare_import(user_folder):
    # the check above can fail: a bare `import train` in that folder does reach the user's file
    res = subprocess.run([sys.executable, "-c", "import train"], cwd=user_folder, capture_output=True, text=True,
                         env=_env(), timeout=60)
    assert res.returncode != 0 and "the user's own train.py was imported" in res.stderr
