"""The cached input geometry (``model.input_geometry``, ``hgac.train.geometry.GeometryCache``, ``hgac.train
--geometry-cache``): given back to the model it gives the outputs and gradients of a plain call, the Chamfer loss
from the copied points' cached terms is the plain loss, the trainer's loss curve and validations do not change with
it, each sample's geometry is computed once, and bad indices are refused.
"""

from __future__ import annotations

import math

import pytest
import torch
from tiny_config import TINY, TINY_EGI
from tiny_config import TINY_TRAIN as TINY_2048

from hgac.augment import yaw_augment
from hgac.losses import KEPT_TERMS, chamfer_loss, total_loss
from hgac.models import create_model
from hgac.models.hga_encoder import knn_graph
from hgac.models.hgacnet import HGACNet
from hgac.ops import farthest_point_sample, gather_points, nearest_neighbor
from hgac.train import TrainConfig, read_metrics, train
from hgac.train.geometry import GeometryCache

pytestmark = pytest.mark.filterwarnings("ignore::hgac.models.image_encoder.RandomImageEncoderWarning")


def _cloud(batch: int, n: int, seed: int = 0) -> torch.Tensor:
    """Unit-ball-ish clouds with exact duplicates at the end (the dataset pads sparse views that way) and a grid
    patch (exact distance ties), where index choices are most fragile."""
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(batch, n, 3, generator=g) * 2 - 1
    side = int(math.sqrt(n // 4))
    grid = torch.stack(torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij"), -1).reshape(-1, 2)
    pts[:, : side * side, :2] = grid.float() / side - 0.5
    pts[:, : side * side, 2] = 0.25
    pts[:, -n // 8 :] = pts[:, : n // 8]
    return pts


def _image(model, batch: int, seed: int = 1) -> dict[str, object]:
    """The image keyword of ``model``'s forward: random tokens for a frozen encoder, random images for a trainable
    one (EGIINet's patch embedding), nothing without an image branch."""
    if model.image_encoder is None:
        return {}
    g = torch.Generator().manual_seed(seed)
    if not model.image_encoder.frozen:
        return {"rgb": torch.rand(batch, 3, model.config.image_size, model.config.image_size, generator=g)}
    return {"image_tokens": tuple(torch.randn(batch, n, c, generator=g) for n, c in model.image_encoder.token_shapes)}


def _step(model, partial, image, gt, geometry):
    """One training step's outputs, loss and gradients (no optimizer step: the weights stay)."""
    model.zero_grad(set_to_none=True)
    out = model(partial, **image, **geometry)
    loss = total_loss(out, gt, model.config)["loss"]
    loss.backward()
    return out, float(loss.detach()), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("name, sizes", [("hgacnet-cpu", TINY), ("hgacnet-no-image-cpu", TINY),
                                         ("xmfnet-cpu", TINY), ("egiinet-cpu", TINY_EGI)])
def test_given_geometry_gives_the_outputs_loss_and_gradients_of_a_plain_call(name, sizes):
    model = create_model(name, seed=0, **sizes).train()
    partial = _cloud(3, model.config.num_points)
    image, gt = _image(model, 3), _cloud(3, 192, seed=2)
    geometry = model.input_geometry(partial)
    expected = {"fps_index"} | ({"knn_index"} if isinstance(model, HGACNet) else set())
    assert set(geometry) == expected
    plain_out, plain_loss, plain_grads = _step(model, partial, image, gt, {})
    out, loss, grads = _step(model, partial, image, gt, geometry)
    for key in plain_out:  # the same indices, so the same arithmetic: equal, not just close
        assert torch.equal(out[key], plain_out[key]), key
    assert loss == plain_loss
    assert grads.keys() == plain_grads.keys() and len(grads) > 0
    for key in grads:
        torch.testing.assert_close(grads[key], plain_grads[key], rtol=1e-4, atol=0)
    assert torch.equal(geometry["fps_index"], plain_out["fps_index"])
    assert torch.equal(geometry["fps_index"], farthest_point_sample(partial, model.config.num_fps_points))
    if "knn_index" in geometry:
        assert torch.equal(geometry["knn_index"], knn_graph(partial, model.config.k))


def test_the_given_geometry_is_the_one_used():
    """A geometry that is not the cloud's changes the outputs: forward reads what it is given (a test of the
    equality above that passes because the arguments were ignored would otherwise go unnoticed)."""
    model = create_model("hgacnet-cpu", seed=0, **TINY).eval()
    partial, tokens = _cloud(2, TINY["num_points"]), _image(model, 2)["image_tokens"]
    geometry = model.input_geometry(partial)
    with torch.no_grad():
        plain = model(partial, image_tokens=tokens)
        other_knn = model(partial, image_tokens=tokens, knn_index=geometry["knn_index"].flip(0))
        other_fps = model(partial, image_tokens=tokens, fps_index=geometry["fps_index"].flip(0))
    assert not torch.allclose(other_knn["coarse"], plain["coarse"])
    assert torch.equal(other_fps["coarse"], plain["coarse"])  # the FPS points are only appended
    assert not torch.equal(other_fps["completion"], plain["completion"])


def test_bad_geometry_is_refused_naming_what_was_expected():
    model = create_model("hgacnet-cpu", seed=0, **TINY).eval()
    n, k = TINY["num_points"], TINY["k"]
    partial, tokens = _cloud(2, n), _image(model, 2)["image_tokens"]
    good = model.input_geometry(partial)["knn_index"]
    for bad, what in ((good[:1], r"shape \(1, 256, 4\)"), (good.float(), "torch.float32"),
                      (good[..., :2], r"shape \(2, 256, 2\)"), (good + n, f"values in \\[{n}, "),
                      (good - 1, r"values in \[-1, "), (good.numpy(), "ndarray")):
        with pytest.raises(ValueError, match=f"knn_index of shape \\[2, {n}, {k}\\].*{what}"):
            model(partial, image_tokens=tokens, knn_index=bad)
    with pytest.raises(ValueError, match="NaN or inf"):
        model.input_geometry(torch.full((1, n, 3), float("nan")))
    with pytest.raises(ValueError, match="has no input_geometry"):
        GeometryCache(torch.nn.Linear(3, 3))


def test_geometry_cache_computes_each_sample_once_and_serves_it_in_batch_order():
    model = create_model("hgacnet-cpu", seed=0, **TINY)
    clouds, gts = _cloud(4, TINY["num_points"]), _cloud(4, 192, seed=5)
    paths = [f"s{i}" for i in range(4)]
    cache, calls = GeometryCache(model), []

    def clouds_of(idx):
        def get():
            calls.append(list(idx))
            return clouds[idx], gts[idx]
        return get

    cpu = torch.device("cpu")
    first = cache.for_batch([paths[i] for i in (0, 1)], clouds_of([0, 1]), cpu)
    mixed = cache.for_batch([paths[i] for i in (2, 0, 3, 1)], clouds_of([2, 0, 3, 1]), cpu)
    again = cache.for_batch([paths[i] for i in (3, 2)], clouds_of([3, 2]), cpu)
    assert calls == [[0, 1], [2, 0, 3, 1]] and cache.computed == 4 and len(cache) == 4  # the last batch: no call
    direct = model.input_geometry(clouds)
    kept = gather_points(clouds, direct["fps_index"])
    terms = {KEPT_TERMS[0]: nearest_neighbor(kept, gts)[1], KEPT_TERMS[1]: nearest_neighbor(gts, kept)[1]}
    for got, order in ((first, [0, 1]), (mixed, [2, 0, 3, 1]), (again, [3, 2])):
        assert set(got.model) == set(direct) and set(got.loss) == set(KEPT_TERMS)
        for key, value in direct.items():
            assert got.model[key].dtype == torch.long and torch.equal(got.model[key], value[order])
        for key, value in terms.items():
            assert got.loss[key].dtype == torch.long and torch.equal(got.loss[key], value[order])
    assert cache.entries["s0"]["knn_index"].dtype == torch.int16  # 66 KB per 2048-point sample, not 264 KB
    with pytest.raises(ValueError, match="item paths"):
        cache.for_batch("s0", clouds_of([0]), cpu)
    with pytest.raises(ValueError, match="gave 4 clouds and 4 ground truths for a batch of 1"):
        cache.for_batch(["new"], lambda: (clouds, gts), cpu)


@pytest.mark.parametrize("target, metric", [("both", "l2"), ("completion", "l2"), ("completion", "l1"),
                                            ("predicted", "l2")])
def test_the_loss_from_the_copied_points_cached_terms_is_the_plain_loss(target, metric):
    """``chamfer_loss`` with the KEPT_TERMS finds the completion's nearest neighbours from the predicted points' and
    the copied points' given ones, and gathers the distances as the plain search does: the loss and its gradients
    are the plain ones, bit for bit."""
    model = create_model("hgacnet-cpu", seed=0, **{**TINY, "cd_target": target, "cd_loss": metric}).train()
    partial, image, gt = _cloud(3, TINY["num_points"]), _image(model, 3), _cloud(3, 192, seed=2)
    cache = GeometryCache(model)
    geometry = cache.for_batch(["a", "b", "c"], lambda: (partial, gt), torch.device("cpu"))
    plain_out, plain_loss, plain_grads = _step(model, partial, image, gt, geometry.model)

    model.zero_grad(set_to_none=True)
    out = {**model(partial, **image, **geometry.model), **geometry.loss}
    loss = total_loss(out, gt, model.config)
    loss["loss"].backward()
    assert float(loss["loss"].detach()) == plain_loss
    for key, grad in plain_grads.items():
        assert torch.equal(model.get_parameter(key).grad, grad), key
    for key in plain_out:
        assert torch.equal(out[key], plain_out[key])
    per_sample = chamfer_loss(out, gt, model.config, reduction="none")
    assert per_sample.shape == (3,)
    assert torch.equal(per_sample, chamfer_loss(plain_out, gt, model.config, reduction="none"))
    wrong = {**out, KEPT_TERMS[1]: out[KEPT_TERMS[1]][:, :10]}
    with pytest.raises(ValueError, match="kept_gt_index.*must be"):
        chamfer_loss(wrong, gt, model.config)


def test_a_yaw_turn_keeps_the_distances_the_cached_geometry_rests_on():
    """The cache holds the geometry of the unturned clouds (the trainer fills it before augmentation). A turn about
    z keeps every distance: on clouds without near-ties the turned cloud's own geometry is the same."""
    model = create_model("hgacnet-cpu", seed=0, **TINY)
    g = torch.Generator().manual_seed(3)
    partial = (torch.rand(3, TINY["num_points"], 3, generator=g) * 2 - 1).double()  # float64: ties stay far
    batch = {"partial": partial, "complete": partial, "class_index": torch.tensor([0, 1, 2]),
             "sample_index": torch.tensor([4, 5, 6])}
    turned = yaw_augment(batch, seed=0, epoch=1)["partial"]
    assert not torch.allclose(turned, partial)
    torch.testing.assert_close(torch.cdist(turned, turned), torch.cdist(partial, partial))
    model = model.double()
    assert all(torch.equal(a, b) for a, b in zip(model.input_geometry(partial).values(),
                                                 model.input_geometry(turned).values(), strict=True))


# ---------------------------------------------------------------------------------------------- the trainer
def _run(data, out, **kw) -> list[dict]:
    cfg = TrainConfig(data=data, out=out, model_overrides=TINY_2048, epochs=2, batch_size=4, progress=False, **kw)
    train(cfg)
    return read_metrics(out / "metrics.jsonl")


def _assert_same_curve(a: list[dict], b: list[dict], rtol: float) -> None:
    assert [(r["kind"], r["step"]) for r in a] == [(r["kind"], r["step"]) for r in b]
    for ra, rb in zip(a, b, strict=True):
        for key in ("loss", "cd", "contrast", "cd_mm2", "fscore@5mm"):
            if key in ra:
                assert ra[key] == pytest.approx(rb[key], rel=rtol), (ra, rb)


@pytest.mark.ycb
def test_training_with_the_geometry_cache_follows_the_uncached_curve(small_dataset, tmp_path, monkeypatch):
    """2 epochs (6 steps, in other batch compositions each epoch) and 2 validations: the cached run's losses and
    validation metrics are the uncached run's, at the distributed test's tolerance, and every training and
    validation sample's geometry was computed once (12 + 3)."""
    rows: list[int] = []
    real = HGACNet.input_geometry

    def counting(self, partial):
        rows.append(partial.shape[0])
        return real(self, partial)

    monkeypatch.setattr(HGACNet, "input_geometry", counting)
    cached = _run(small_dataset, tmp_path / "cached")
    assert sum(rows) == 15
    plain = _run(small_dataset, tmp_path / "plain", geometry_cache=False)
    assert sum(rows) == 15  # the uncached run never asked for it
    assert len(plain) == 8
    _assert_same_curve(cached, plain, rtol=1e-4)


@pytest.mark.ycb
def test_yaw_augmented_training_with_the_geometry_cache_follows_the_uncached_curve(small_dataset, tmp_path):
    """Under yaw augmentation both runs give the model the unturned clouds' geometry (the uncached one computes it
    every step), so the curves agree as without augmentation. (Computed from the turned float32 clouds instead,
    the FPS of this dataset's depth clouds flips near-ties: the curves then differed by up to 7e-3 relative.)"""
    cached = _run(small_dataset, tmp_path / "cached", yaw_augmentation=True)
    plain = _run(small_dataset, tmp_path / "plain", yaw_augmentation=True, geometry_cache=False)
    _assert_same_curve(cached, plain, rtol=1e-4)
    unturned = _run(small_dataset, tmp_path / "unturned")
    assert cached[0]["loss"] != pytest.approx(unturned[0]["loss"], rel=1e-3)  # the turn reached the model
