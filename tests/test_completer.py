"""Tests of hgac.completer (Completer, hgac.complete): frames, resampling, validation, checkpoints, at tiny sizes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image
from tiny_config import N_OUT, TINY

import hgac
from hgac.completer import Completer, complete
from hgac.models import create_model
from hgac.models.checkpoint import CheckpointError, save_checkpoint

pytestmark = pytest.mark.filterwarnings("ignore::hgac.models.image_encoder.RandomImageEncoderWarning")



@pytest.fixture(scope="module")
def model():
    return create_model("hgacnet", seed=0, **TINY).eval()


@pytest.fixture(scope="module")
def completer(model):
    return Completer(model)


def object_cloud(n: int = 300, seed: int = 0, offset=(0.3, -0.2, 0.05)) -> np.ndarray:
    """A box-ish partial cloud of ~10 cm, in metres, away from the origin."""
    rng = np.random.default_rng(seed)
    return (rng.uniform(-0.05, 0.05, size=(n, 3)) * [1.0, 0.6, 0.3] + offset).astype(np.float32)


def crop(seed: int = 1, size=(224, 224)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(*size, 3), dtype=np.uint8)


def nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each row of a to its nearest row of b."""
    return np.sqrt(((a[:, None, :].astype(np.float64) - b[None, :, :]) ** 2).sum(-1)).min(axis=1)


def test_output_shape_dtype_and_frame(completer):
    x = object_cloud()
    out = completer(x, crop())
    assert out.shape == (N_OUT, 3) and out.dtype == np.float32
    assert np.isfinite(out).all()
    # the last num_fps_points rows are points of the input (FPS skip of the decoder), back in metres
    assert nearest(out[-64:], x).max() < 1e-6
    # the completion lies around the input object, not around the origin of the network frame
    assert np.linalg.norm(out.mean(0) - x.mean(0)) < 0.15  # dropping the centre in invert() would give 0.36


@pytest.mark.parametrize("n", [300, 200, 256])  # FPS down, duplicates up, unchanged
def test_translation_and_scale_equivariance(completer, n):
    x = object_cloud(n).astype(np.float64)
    rgb = crop()
    base = completer(x, rgb)
    t = np.array([1.5, -2.0, 0.7])
    np.testing.assert_allclose(completer(x + t, rgb), base + t, atol=1e-6)
    s = 2.5
    np.testing.assert_allclose(completer(x * s, rgb), base * s, atol=1e-6)


def test_input_types_and_dtypes(completer):
    x = object_cloud()
    rgb = crop()
    a = completer(x, rgb)
    b = completer(torch.from_numpy(x), torch.from_numpy(rgb))
    np.testing.assert_array_equal(a, b)
    c = completer(x.astype(np.float64), rgb)
    assert c.dtype == np.float64
    np.testing.assert_allclose(c, a, atol=1e-6)
    np.testing.assert_allclose(completer(x.tolist(), rgb), a, atol=1e-6)


def test_deterministic_and_batch_equals_single(completer):
    xs = [object_cloud(300, 0), object_cloud(120, 1), object_cloud(256, 2)]
    rgbs = [crop(1), crop(2), crop(3)]
    singles = [completer(x, r) for x, r in zip(xs, rgbs, strict=True)]
    small = Completer(completer.model, batch_size=2)  # two forward passes
    batch = small.complete_batch(xs, rgbs)
    assert batch.shape == (3, N_OUT, 3)
    for s, b in zip(singles, batch, strict=True):
        np.testing.assert_allclose(b, s, atol=1e-6)
    np.testing.assert_array_equal(completer(xs[1], rgbs[1]), singles[1])  # seeded duplicate draw: repeatable


def test_resampling_rule(completer):
    few = object_cloud(10)
    p = completer.prepare_partial(few)
    assert p.shape == (256, 3) and p.dtype == torch.float64
    np.testing.assert_array_equal(p[:10].numpy(), few.astype(np.float64))  # all points, then duplicates
    assert nearest(p.numpy(), few).max() == 0.0
    torch.testing.assert_close(completer.prepare_partial(few), p)
    other = Completer(completer.model, seed=5).prepare_partial(few)
    assert not torch.equal(other, p)


def test_rgb_resize_matches_pil_bilinear(completer):
    x = object_cloud()
    big = crop(4, (300, 300))
    small = np.array(Image.fromarray(big).resize((224, 224), Image.BILINEAR))
    np.testing.assert_array_equal(completer(x, big), completer(x, small))
    t = completer.prepare_rgb(small)
    assert t.shape == (3, 224, 224) and float(t.max()) <= 1.0 and float(t.min()) >= 0.0
    torch.testing.assert_close(t, torch.from_numpy(small).permute(2, 0, 1).float() / 255)
    assert completer(x, crop(5, (90, 130))).shape == (N_OUT, 3)  # non-square: stretched


@pytest.mark.parametrize("bad, match", [
    (np.zeros((0, 3), np.float32), "empty"),
    (np.full((10, 3), np.nan, np.float32), "NaN"),
    (np.zeros((10, 2), np.float32), r"\[N, 3\]"),
    (np.zeros((3, 10, 3), np.float32), r"\[N, 3\]"),
    (np.zeros(30, np.float32), r"\[N, 3\]"),
    (np.ones((1, 3), np.float32), "1 copies of one point"),
    (np.tile(np.float32([[0.1, 0.2, 0.3]]), (100, 1)), "100 copies of one point"),
    (np.array([["a", "b", "c"]]), "dtype"),
    ("points", "numpy array or torch tensor"),
])
def test_bad_partial(completer, bad, match):
    with pytest.raises(ValueError, match=match):
        completer(bad, crop())


@pytest.mark.parametrize("bad, match", [
    (None, "uses the image"),
    (np.zeros((224, 224, 3), np.float32), "dtype float32"),
    (np.zeros((3, 224, 224), np.uint8), "channels last"),
    (np.zeros((224, 224, 4), np.uint8), r"\[H, W, 3\]"),
    (np.zeros((224, 224), np.uint8), r"\[H, W, 3\]"),
    ([1, 2, 3], "uint8 array"),
])
def test_bad_rgb(completer, bad, match):
    with pytest.raises(ValueError, match=match):
        completer(object_cloud(), bad)


def test_bad_batch_and_device(completer, model):
    with pytest.raises(ValueError, match="2 clouds but 1 images"):
        completer.complete_batch([object_cloud(), object_cloud()], [crop()])
    with pytest.raises(ValueError, match="at least one"):
        completer.complete_batch([], [])
    with pytest.raises(ValueError, match="sequence"):
        completer.complete_batch(object_cloud(), [crop()])
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            Completer(model, device="cuda")
    with pytest.raises(ValueError, match="device"):
        Completer(model, device="tpu")


def test_model_without_image():
    c = Completer(create_model("hgacnet", seed=0, **TINY, use_image=False, use_closs=False))
    assert not c.uses_image
    assert c(object_cloud()).shape == (N_OUT, 3)


def test_named_model_untrained():
    c = Completer("hgacnet-cpu")
    assert c.num_points == 2048 and c.num_output_points == 2048 and "hgacnet-cpu" in repr(c)


def test_from_checkpoint_and_hgac_complete(tmp_path, model, completer):
    path = save_checkpoint(tmp_path / "tiny.pt", model, model.config.to_dict(), model_name="tiny",
                           frozen_encoder="include")
    loaded = Completer.from_checkpoint(path)
    assert loaded.checkpoint == path and loaded.model_name == "tiny"
    x, rgb = object_cloud(), crop()
    want = completer(x, rgb)
    np.testing.assert_array_equal(loaded(x, rgb), want)
    np.testing.assert_array_equal(hgac.complete(x, rgb, checkpoint=path), want)  # lazy re-export, callable
    np.testing.assert_array_equal(complete(x, rgb, model=model), want)
    np.testing.assert_array_equal(complete(x, rgb, model=loaded), want)
    assert hgac.Completer is Completer
    # by default the frozen encoder is left out: its portable random weights are rebuilt from their seed
    slim = save_checkpoint(tmp_path / "slim.pt", model, model.config.to_dict(), model_name="tiny")
    assert slim.stat().st_size < path.stat().st_size
    np.testing.assert_array_equal(Completer.from_checkpoint(slim)(x, rgb), want)
    with pytest.raises(ValueError, match="exactly one"):
        complete(x, rgb)
    with pytest.raises(CheckpointError, match="not found"):
        Completer.from_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError):
        complete(x, rgb, checkpoint=tmp_path / "junk.pt")


@pytest.mark.ycb
def test_on_a_dataset_sample(small_dataset, completer):
    from hgac.data import load_sample

    s = load_sample(next((small_dataset / "samples" / "061_foam_brick").glob("*.npz")))
    out = completer(s["partial"], s["rgb"])
    assert out.shape == (N_OUT, 3)
    assert nearest(out[-64:], s["partial"]).max() < 1e-6  # world frame, metres


def test_checkpoint_of_a_hub_pretrained_config_loads_offline(tmp_path, model):
    """Weights stored in the file: loading must not try to fetch the hub weights the config names."""
    from hgac.models.checkpoint import load_model

    config = dict(model.config.to_dict(), image_pretrained="hub")
    path = save_checkpoint(tmp_path / "hub.pt", model, config, model_name="tiny-hub", frozen_encoder="include")
    loaded, payload = load_model(path)
    assert payload["model_config"]["image_pretrained"] == "hub"
    x, rgb = object_cloud(), crop()
    np.testing.assert_array_equal(Completer(loaded)(x, rgb), Completer(model)(x, rgb))


def test_a_run_folder_given_as_checkpoint_names_its_best_pt(tmp_path, model):
    run = tmp_path / "run"
    save_checkpoint(run / "best.pt", model, model.config.to_dict(), model_name="tiny")
    with pytest.raises(CheckpointError, match=r"is a folder.*pass .*best.pt"):
        Completer.from_checkpoint(run)


def test_views_share_one_image_encoding(completer, model, monkeypatch):
    """K variants of one view: the image is encoded once, and each completion equals its own full call."""
    xs = [object_cloud(300, 0), object_cloud(200, 1), object_cloud(256, 2)]
    rgb = crop(3)
    singles = [completer(x, rgb) for x in xs]
    calls = []
    encoder = model.image_encoder
    monkeypatch.setattr(encoder, "forward", lambda img, _f=encoder.forward: calls.append(img.shape[0]) or _f(img))
    views = Completer(model, batch_size=2).complete_views(xs, rgb)  # two forward passes, one encoding
    assert calls == [1]
    assert views.shape == (3, N_OUT, 3) and views.dtype == np.float32
    for s, v in zip(singles, views, strict=True):
        np.testing.assert_allclose(v, s, atol=1e-5)
    assert completer.complete_views([xs[0].astype(np.float64)], rgb).dtype == np.float64
    with pytest.raises(ValueError, match="uses the image"):
        completer.complete_views(xs)
    with pytest.raises(ValueError, match="at least one"):
        completer.complete_views([], rgb)
    with pytest.raises(ValueError, match="sequence"):
        completer.complete_views(xs[0], rgb)
    blind = Completer(create_model("hgacnet", seed=0, **TINY, use_image=False, use_closs=False))
    np.testing.assert_array_equal(blind.complete_views(xs[:1]), blind.complete_batch(xs[:1]))
