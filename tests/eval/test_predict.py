import numpy as np
import pytest
from PIL import Image

from kbr.eval.predict import (
    LOADERS,
    is_torchscript,
    list_images,
    load_model,
    load_preds,
    predict,
    read_image,
    register_loader,
    save_preds,
    write_viz,
)
from kbr.eval.viz import colourise

torch = pytest.importorskip("torch")


def test_torchscript_detected_and_loaded(tiny_model, tmp_path):
    assert is_torchscript(tiny_model)
    torch.save({"model": {}}, tmp_path / "last.pt")  # a plain checkpoint is not TorchScript
    assert not is_torchscript(tmp_path / "last.pt")
    with pytest.raises(ValueError, match="not a checkpoint any loader knows"):
        load_model(tmp_path / "last.pt")
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "missing.pt")
    model = load_model(tiny_model)
    assert model(torch.rand(2, 3, 8, 16)).shape == (2, 1, 8, 16)


def test_registry_takes_a_new_loader(tmp_path):
    ckpt = tmp_path / "best.pt"
    ckpt.write_bytes(b"kbr")
    calls = []
    register_loader("fake", lambda p: p.name == "best.pt", lambda p, d: calls.append((p, d)) or "model")
    try:
        assert load_model(ckpt, "cpu") == "model" and calls == [(ckpt, "cpu")]
        assert LOADERS[0].name == "fake"
    finally:
        LOADERS[:] = [x for x in LOADERS if x.name != "fake"]


def test_predict_shapes_and_output_forms(tiny_model, scene):
    images = list(scene[0])
    model = load_model(tiny_model)
    pred = predict(model, images, (32, 64), batch_size=3)
    assert pred.shape == (4, 32, 64) and pred.dtype == np.float32 and (pred > 0).all()

    def squeezed(x):
        return model(x)[:, 0]

    assert np.allclose(predict(squeezed, images, (32, 64)), pred)
    with pytest.raises(ValueError, match="expected"):
        predict(lambda x: x, images, (32, 64))


def test_images_and_preds_io(tmp_path, scene_dir):
    folder, paths = scene_dir
    (folder / "notes.txt").write_text("not an image")
    assert list_images(folder) == sorted(paths)
    with pytest.raises(ValueError, match="no images"):
        list_images(tmp_path)
    assert read_image(np.zeros((4, 5), np.uint8)).shape == (4, 5, 3)
    (tmp_path / "bad.png").write_bytes(b"nope")
    with pytest.raises(ValueError, match="cannot read"):
        read_image(tmp_path / "bad.png")
    p = save_preds(tmp_path / "p.npz", np.ones((2, 3, 4)))
    assert load_preds(p).shape == (2, 3, 4)
    with pytest.raises(ValueError, match=r"\(N, H, W\)"):
        save_preds(tmp_path / "q.npz", np.ones((3, 4)))


def test_viz_side_by_side(tmp_path, scene):
    images = scene[0][:2]
    out = write_viz(tmp_path / "viz", images, np.random.default_rng(0).random((2, 10, 20)), names=["a", "b"])
    assert [p.name for p in out] == ["a.png", "b.png"]
    assert Image.open(out[0]).size == (2 * images.shape[2] + 64, images.shape[1])  # input | disparity | colour bar
    col = colourise(np.array([[0.0, 1.0], [2.0, np.nan]]))
    assert col.shape == (2, 2, 3) and col[0, 0].sum() == 0 and col[1, 1].sum() == 0 and col[1, 0].sum() > 0


def test_viz_scales_each_map_to_its_own_percentiles(tmp_path, scene):
    from kbr.eval.viz import disparity_range

    # predictions between 3.9 and 6.3 span the whole colour map, not its top third
    disp = np.linspace(3.9, 6.3, 200, dtype=np.float32).reshape(10, 20)
    lo, hi = disparity_range(disp)
    assert lo == pytest.approx(np.percentile(disp, 5)) and hi == pytest.approx(np.percentile(disp, 95))
    col = colourise(disp, cmap="gray")
    assert col[0, 0, 0] == 0 and col[-1, -1, 0] == 255
    assert colourise(disp, cmap="gray", vmin=0, vmax=10)[-1, -1, 0] < 170  # a fixed range
    assert disparity_range(np.full((4, 4), 2.0)) == (1.0, 3.0)  # a constant map sits mid-range
    out = write_viz(tmp_path / "v", scene[0][:1], disp[None], vmin=0.0, vmax=10.0)
    assert np.asarray(Image.open(out[0]))[:, -64:].std() > 0  # the colour bar is drawn


def test_quickstart_size_rule():
    from kbr.eval.sizes import quickstart_size

    # api/quickstart/run.py get_img_shape: 640 wide (landscape) or 384 high (portrait), int() then round to 32
    assert quickstart_size(50, 90) == (352, 640) and quickstart_size(90, 50) == (384, 224)
    assert quickstart_size(1216, 1936) == (416, 640) and quickstart_size(375, 1242) == (192, 640)
    assert quickstart_size(720, 1280) == (352, 640)
    assert quickstart_size(400, 640) == (384, 640)  # 400 / 32 = 12.5: Python's round halves to even


def test_folder_inputs_resize_as_the_quickstart(tmp_path, scene):
    # a model that returns its input's first channel: the resize itself is what it predicts
    img = scene[0][0]

    def first(x):
        return x[:, 0]

    pil = predict(first, [img], (24, 40), resample="pil")
    tch = predict(first, [img], (24, 40), resample="torch")
    ref = torch.nn.functional.interpolate(torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255, size=(24, 40),
                                          mode="bilinear", align_corners=False)[0, 0].numpy()
    assert np.allclose(tch[0], ref, atol=1e-6) and not np.allclose(pil[0], ref, atol=1e-3)
    with pytest.raises(ValueError, match="resample"):
        predict(first, [img], (24, 40), resample="cv2")


def test_a_folder_of_mixed_sizes_predicts_each_at_its_own_size(tmp_path, tiny_model, scene):
    from typer.testing import CliRunner

    from kbr.cli import app
    from kbr.eval.runner import run_score
    from kbr.eval.targets import save_targets

    folder = tmp_path / "mixed"
    folder.mkdir()
    Image.fromarray(np.zeros((200, 330, 3), np.uint8)).save(folder / "a_landscape.png")
    Image.fromarray(np.zeros((330, 200, 3), np.uint8)).save(folder / "b_portrait.png")
    Image.fromarray(np.zeros((210, 340, 3), np.uint8)).save(folder / "c_landscape.png")
    res = CliRunner().invoke(app, ["eval", "predict", str(tiny_model), str(folder), "--out", str(tmp_path / "p.npz")])
    assert res.exit_code == 0 and "at 2 sizes (384x224, 384x640: zero-padded" in res.output, res.output
    with np.load(tmp_path / "p.npz") as z:  # padded to the largest, the true sizes in `shape`
        assert z["pred"].shape == (3, 384, 640) and z["shape"].tolist() == [[384, 640], [384, 224], [384, 640]]
        assert z["size"].tolist() == [[384, 640], [384, 224], [384, 640]]
        assert (z["pred"][1, :, 224:] == 0).all()
    pred = load_preds(tmp_path / "p.npz")
    assert [p.shape for p in pred] == [(384, 640), (384, 224), (384, 640)] and (pred[1] > 0).all()
    # scoring takes the maps at their own sizes
    depth = [np.full((200, 330), 5.0, np.float32), np.full((330, 200), 5.0, np.float32),
             np.full((210, 340), 5.0, np.float32)]
    save_targets(tmp_path / "t.npz", depth, np.eye(3), cloud=False)
    assert run_score(tmp_path / "p.npz", tmp_path / "t.npz", align="median")["n_scored"] == 3
    # one size for all when the folder agrees: a plain (N, H, W) array, no `shape`
    save_preds(tmp_path / "u.npz", [np.ones((4, 6)), np.ones((4, 6))])
    with np.load(tmp_path / "u.npz") as z:
        assert z["pred"].shape == (2, 4, 6) and "shape" not in z.files


def test_our_checkpoints_default_to_the_size_they_were_trained_at():
    from kbr.eval.sizes import default_sizes, trained_size

    img = np.zeros((480, 640, 3), np.uint8)
    assert default_sizes([img], (480, 640)) == [(480, 640)]  # NYUD-v2 as the authors predict it
    assert default_sizes([img], (480, 640), trained=(64, 96)) == [(64, 96)]  # a `tiny` model: its data.size
    assert default_sizes([img], (192, 640), trained=(384, 640)) == [(192, 640)]  # KBR (640 wide): unchanged
    assert default_sizes([img, img[:, :300]], trained=(64, 96)) == [(64, 96), (64, 32)]  # the quickstart rule, scaled
    assert trained_size(__file__) is None  # not a checkpoint of ours


def test_trained_size_reads_the_checkpoint_config(tmp_path):
    from kbr.eval.sizes import trained_size

    torch.save({"kbr_format": 1, "config": {"data": {"size": [64, 96]}}}, tmp_path / "best.pt")
    assert trained_size(tmp_path / "best.pt") == (64, 96)


def test_predict_viz_range_option(tmp_path, tiny_model, scene_dir):
    from typer.testing import CliRunner

    from kbr.cli import app

    args = ["eval", "predict", str(tiny_model), str(scene_dir[0]), "--out", str(tmp_path / "p.npz"), "--viz",
            str(tmp_path / "viz")]
    res = CliRunner().invoke(app, [*args, "--viz-range", "0:0.5"])
    assert res.exit_code == 0, res.output
    assert len(list((tmp_path / "viz").glob("*.png"))) == 4
    res = CliRunner().invoke(app, [*args, "--viz-range", "0.5:0"])
    assert res.exit_code == 2 and "HI must exceed LO" in res.output


def test_predict_viz_on_targets_draws_panels_with_the_ground_truth(tmp_path, tiny_model, scene, scene_dir):
    from PIL import Image
    from typer.testing import CliRunner

    from kbr.cli import app
    from kbr.eval.targets import save_targets

    _, depth, K = scene
    targets = save_targets(tmp_path / "scene.npz", depth, K, images=scene_dir[1], cloud=False)
    res = CliRunner().invoke(app, ["eval", "predict", str(tiny_model), str(targets), "--out", str(tmp_path / "p.npz"),
                                   "--size", "32x64", "--viz", str(tmp_path / "viz")])
    assert res.exit_code == 0, res.output
    pngs = sorted((tmp_path / "viz").glob("*.png"))
    assert len(pngs) == 4
    h, w = depth.shape[1:]
    with Image.open(pngs[0]) as im:  # input | prediction | ground truth | bar | error | bar, under a label strip
        assert im.size == (4 * w + 2 * 64, h + 16)


def test_predict_viz_panels_never_collide_or_replace(tmp_path, tiny_model, scene_dir):
    """--viz names a folder's panels as its depth files: a.png and a.jpg side by side are refused (both would
    write a.png, the second over the first), and a panel that exists is refused before the model runs."""
    import shutil

    from typer.testing import CliRunner

    from kbr.cli import app

    src = tmp_path / "imgs"
    src.mkdir()
    first = sorted(scene_dir[0].iterdir())[0]
    shutil.copy(first, src / "a.png")
    Image.open(first).convert("RGB").save(src / "a.jpg")
    res = CliRunner().invoke(app, ["eval", "predict", str(tiny_model), str(src), "--out", str(tmp_path / "p.npz"),
                                   "--viz", str(tmp_path / "viz")])
    assert res.exit_code == 2 and "would both write a.*" in res.output, res.output
    assert not (tmp_path / "viz").exists() and not (tmp_path / "p.npz").exists()
    (src / "a.jpg").rename(src / "b.jpg")
    args = ["eval", "predict", str(tiny_model), str(src), "--viz", str(tmp_path / "viz")]
    assert CliRunner().invoke(app, [*args, "--out", str(tmp_path / "p.npz")]).exit_code == 0
    assert sorted(p.name for p in (tmp_path / "viz").iterdir()) == ["a.png", "b.png"]
    before = (tmp_path / "viz" / "a.png").read_bytes()
    res = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "p2.npz")])
    assert res.exit_code == 2 and "viz/a.png: exists already: choose another --viz, or --force" in res.output
    assert not (tmp_path / "p2.npz").exists() and (tmp_path / "viz" / "a.png").read_bytes() == before
    assert CliRunner().invoke(app, [*args, "--out", str(tmp_path / "p2.npz"), "--force"]).exit_code == 0
