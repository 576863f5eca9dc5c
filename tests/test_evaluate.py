"""Tests of hgac.metrics (hand-computed values, float64 brute force, invariances) and hgac.evaluate (CLI,
baselines with exact expected metrics, checkpoints, aggregates, output files, bad inputs)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_config import TINY

from hgac.completer import Completer
from hgac.data import load_sample
from hgac.evaluate import EvaluateConfig, evaluate, format_table, main
from hgac.metrics import METRICS, completion_metrics, mean_metrics
from hgac.models import create_model
from hgac.models.checkpoint import save_checkpoint
from hgac.normalize import reference_frame
from hgac.ops import chamfer_distance, f_score

pytestmark = pytest.mark.filterwarnings("ignore::hgac.models.image_encoder.RandomImageEncoderWarning")


SMALL_SPLITS = {"061_foam_brick": "known", "009_gelatin_box": "known", "004_sugar_box": "unknown"}



# ---------------------------------------------------------------------------------------------- metrics
def test_metrics_hand_computed():
    # gt: two points 0.2 m apart -> reference frame centre (0, 0.1, 0), scale 0.1 (squared 0.01)
    gt = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.2, 0.0]]], dtype=torch.float64)
    pred = torch.tensor([[[0.0, 0.0, 0.0], [0.003, 0.0, 0.0]]], dtype=torch.float64)
    m = completion_metrics(pred, gt)
    assert set(m) == set(METRICS) and all(v.shape == (1,) and v.dtype == torch.float64 for v in m.values())
    # pred -> gt squared: [0, 9e-6] (mean 4.5e-6); gt -> pred: [0, 0.04] (mean 0.02)
    assert m["cd_m2"].item() == pytest.approx(0.0200045, rel=1e-9)
    assert m["cd_mm2"].item() == pytest.approx(20004.5, rel=1e-9)
    # reference frame: squared distances / 0.01 -> [0, 9e-4] and [0, 4]; CD = (4.5e-4 + 2) * 1000
    assert m["cd_ref_x1e3"].item() == pytest.approx(2000.45, rel=1e-9)
    # F@0.001 (squared): 9e-4 < 1e-3 -> precision 1 (Euclidean 0.03 < 0.0316), recall 1/2 -> F = 2/3
    assert m["fscore_ref@0.001"].item() == pytest.approx(2 / 3, rel=1e-12)
    # F@5mm (Euclidean): [0, 3 mm] both inside -> P = 1, [0, 200 mm] -> R = 1/2
    assert m["fscore@5mm"].item() == pytest.approx(2 / 3, rel=1e-12)


def test_metrics_squared_threshold_and_zero_fscore():
    gt = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.2, 0.0]]], dtype=torch.float64)
    # 4 mm off in metres = 0.04 in the reference frame: squared 0.0016 > 0.001 although 0.04 > 0.001 too
    near = gt + torch.tensor([0.004, 0.0, 0.0], dtype=torch.float64)
    m = completion_metrics(near, gt)
    assert m["fscore_ref@0.001"].item() == 0.0 and m["fscore@5mm"].item() == 1.0
    # 3 mm = 0.03 ref: squared 0.0009 < 0.001 -> counted (a Euclidean 0.001 threshold would reject it)
    m = completion_metrics(gt + torch.tensor([0.003, 0.0, 0.0], dtype=torch.float64), gt)
    assert m["fscore_ref@0.001"].item() == 1.0
    far = gt + 1.0
    m = completion_metrics(far, gt)
    assert m["fscore_ref@0.001"].item() == 0.0 and m["fscore@5mm"].item() == 0.0


def brute_force(pred: torch.Tensor, gt: torch.Tensor) -> dict[str, torch.Tensor]:
    """Independent float64 reference: explicit reference-frame transform, full distance matrices, loops."""
    out = {k: [] for k in METRICS}
    for p, g in zip(pred.double(), gt.double(), strict=True):
        c = g.mean(0)
        s = (g - c).norm(dim=1).max()
        for frame, (pp, gg) in (("ref", ((p - c) / s, (g - c) / s)), ("m", (p, g))):
            d = ((pp[:, None, :] - gg[None, :, :]) ** 2).sum(-1)
            d_pg, d_gp = d.min(dim=1).values, d.min(dim=0).values
            cd = d_pg.mean() + d_gp.mean()
            if frame == "ref":
                thr, a, b = 1e-3, d_pg, d_gp
            else:
                thr, a, b = 5e-3, d_pg.sqrt(), d_gp.sqrt()
            prec, rec = (a < thr).double().mean(), (b < thr).double().mean()
            f = 2 * prec * rec / (prec + rec) if prec + rec > 0 else torch.tensor(0.0, dtype=torch.float64)
            if frame == "ref":
                out["cd_ref_x1e3"].append(cd * 1e3)
                out["fscore_ref@0.001"].append(f)
            else:
                out["cd_m2"].append(cd)
                out["cd_mm2"].append(cd * 1e6)
                out["fscore@5mm"].append(f)
    return {k: torch.stack(v) for k, v in out.items()}


def random_pair(b=3, n=150, m=170, seed=0, scale=0.05, shift=(0.2, 0.1, 0.4)):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(b, m, 3, generator=g, dtype=torch.float64) * scale + torch.tensor(shift, dtype=torch.float64)
    pred = gt[:, :n] + torch.randn(b, n, 3, generator=g, dtype=torch.float64) * scale * 0.05
    return pred, gt


def test_metrics_match_float64_brute_force():
    pred, gt = random_pair()
    m = completion_metrics(pred, gt)
    ref = brute_force(pred, gt)
    assert 0 < m["fscore_ref@0.001"].min() and m["fscore_ref@0.001"].max() < 1  # thresholds actually bite
    assert 0 < m["fscore@5mm"].min() and m["fscore@5mm"].max() < 1
    for k in METRICS:
        torch.testing.assert_close(m[k], ref[k], rtol=1e-10, atol=1e-12)
    # float32 input and one unbatched cloud give the same values
    m32 = completion_metrics(pred.float(), gt.float())
    torch.testing.assert_close(m32["cd_ref_x1e3"], ref["cd_ref_x1e3"], rtol=1e-4, atol=0)
    m1 = completion_metrics(pred[1].numpy(), gt[1].numpy())
    for k in METRICS:
        torch.testing.assert_close(m1[k], ref[k][1:2], rtol=1e-10, atol=1e-12)


def test_metrics_agree_with_hgac_ops():
    pred, gt = random_pair(seed=3)
    m = completion_metrics(pred, gt)
    frame = reference_frame(gt)
    p_ref, g_ref = frame.apply(pred), frame.apply(gt)
    torch.testing.assert_close(m["cd_ref_x1e3"], chamfer_distance(p_ref, g_ref, reduction="none") * 1e3)
    torch.testing.assert_close(m["fscore_ref@0.001"], f_score(p_ref, g_ref, 1e-3, squared=True))
    torch.testing.assert_close(m["cd_m2"], chamfer_distance(pred, gt, reduction="none"))
    torch.testing.assert_close(m["fscore@5mm"], f_score(pred, gt, 5e-3, squared=False))


def test_metrics_invariances():
    pred, gt = random_pair(seed=1)
    m = completion_metrics(pred, gt)
    t, s = torch.tensor([3.0, -1.0, 2.0], dtype=torch.float64), 7.5
    moved = completion_metrics(pred * s + t, gt * s + t)
    for k in ("cd_ref_x1e3", "fscore_ref@0.001"):  # reference frame: similarity-invariant
        torch.testing.assert_close(moved[k], m[k], rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(moved["cd_m2"], m["cd_m2"] * s**2, rtol=1e-9, atol=0)  # metres: squared units
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64))
    rotated = completion_metrics(pred @ q.T + t, gt @ q.T + t)  # rigid motion: every metric unchanged
    for k in METRICS:
        torch.testing.assert_close(rotated[k], m[k], rtol=1e-9, atol=1e-12)


def test_metrics_errors_and_mean():
    pred, gt = random_pair()
    with pytest.raises(ValueError, match="batch size"):
        completion_metrics(pred, gt[:2])
    with pytest.raises(ValueError, match="NaN"):
        completion_metrics(pred * float("nan"), gt)
    with pytest.raises(ValueError, match=r"\[B, N, 3\]"):
        completion_metrics(pred[..., :2], gt)
    assert mean_metrics([{k: 1.0 for k in METRICS}, {k: 3.0 for k in METRICS}]) == {k: 2.0 for k in METRICS}
    assert all(math.isnan(v) for v in mean_metrics([]).values())


# ---------------------------------------------------------------------------------------------- evaluate
def hand_metrics(path: Path, completion_of) -> dict[str, float]:
    """Metrics of one sample computed directly with hgac.ops, float64, from the sample file."""
    s = load_sample(path)
    gt = torch.from_numpy(s["complete"]).double()[None]
    pred = torch.as_tensor(completion_of(s)).double()[None]
    frame = reference_frame(gt)
    p_ref, g_ref = frame.apply(pred), frame.apply(gt)
    cd = chamfer_distance(pred, gt, reduction="none").item()
    return {"cd_ref_x1e3": chamfer_distance(p_ref, g_ref, reduction="none").item() * 1e3,
            "fscore_ref@0.001": f_score(p_ref, g_ref, 1e-3, squared=True).item(),
            "cd_m2": cd, "cd_mm2": cd * 1e6, "fscore@5mm": f_score(pred, gt, 5e-3, squared=False).item()}


@pytest.mark.ycb
def test_partial_baseline_cli(small_dataset, tmp_path, capsys):
    out = tmp_path / "partial"
    assert main(["--model", "partial", "--data", str(small_dataset), "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "| object | split | n | CD x10^-3 | F@0.001 | CD mm^2 | F@5mm |" in printed
    result = json.loads((out / "metrics.json").read_text())
    assert result["format"] == "hgac-evaluation" and result["model"] == {"baseline": "partial"}
    rows = result["samples"]
    assert len(rows) == 3 and result["data"]["n_samples"] == 3  # 1 test sample (index 4) per object
    for r in rows:
        assert r["split"] == "test" and r["sample_index"] == 4
        assert r["object_split"] == SMALL_SPLITS[r["object_key"]]
        want = hand_metrics(small_dataset / r["path"], lambda s: s["partial"])
        for k in METRICS:
            assert r[k] == pytest.approx(want[k], rel=1e-9, abs=1e-12), k
        assert r["cd_ref_x1e3"] > 1.0 and r["fscore_ref@0.001"] < 1.0  # a partial cloud is not complete
    agg = result["aggregates"]
    assert [o["object"] for o in agg["objects"]] == ["004_sugar_box", "009_gelatin_box", "061_foam_brick"]
    assert agg["object_splits"]["known"]["n"] == 2 and agg["object_splits"]["unknown"]["n"] == 1
    known = [r for r in rows if r["object_split"] == "known"]
    for k in METRICS:
        assert agg["object_splits"]["known"]["mean"][k] == pytest.approx(np.mean([r[k] for r in known]))
        assert agg["overall"]["mean"][k] == pytest.approx(np.mean([r[k] for r in rows]))
    md = (out / "metrics.md").read_text()
    assert format_table(result) in md and "| **unknown** | unknown | 1 |" in md
    assert result["data"]["generator"]["n_points"] == 2048 and len(result["data"]["dataset_json_sha256"]) == 64


@pytest.mark.ycb
def test_oracle_baseline_exact(small_dataset):
    result = evaluate(EvaluateConfig(data=small_dataset, model="oracle", split="all", progress=False))
    assert len(result["samples"]) == 15
    assert {r["split"] for r in result["samples"]} == {"train", "test"}
    for r in result["samples"]:
        assert r["cd_ref_x1e3"] == 0.0 and r["cd_m2"] == 0.0 and r["cd_mm2"] == 0.0
        assert r["fscore_ref@0.001"] == 1.0 and r["fscore@5mm"] == 1.0
    assert result["aggregates"]["overall"]["mean"]["cd_ref_x1e3"] == 0.0


@pytest.mark.ycb
def test_metrics_do_not_depend_on_frame_and_objects_filter(small_dataset):
    common = dict(data=small_dataset, model="partial", split="train", objects=("004_sugar_box",), progress=False)
    world = evaluate(EvaluateConfig(**common, frame="world"))
    camera = evaluate(EvaluateConfig(**common, frame="camera", batch_size=3))
    assert len(world["samples"]) == 4 and {r["object_key"] for r in world["samples"]} == {"004_sugar_box"}
    assert list(world["aggregates"]["object_splits"]) == ["unknown"]
    for a, b in zip(world["samples"], camera["samples"], strict=True):  # the camera-frame clouds are float32:
        for k in METRICS:  # a point at a threshold may flip (1 of 2048 points moves an F-Score by < 1e-3)
            assert b[k] == pytest.approx(a[k], rel=1e-4, abs=2e-3 if k.startswith("fscore") else 1e-9), k


@pytest.mark.ycb
def test_checkpoint_evaluation_matches_completer(small_dataset, tmp_path):
    model = create_model("hgacnet", seed=0, **TINY).eval()
    ckpt = save_checkpoint(tmp_path / "tiny.pt", model, model.config.to_dict(), model_name="tiny",
                           training={"epoch": 3, "step": 12, "frame": "world", "optimizer": {"state": object()}})
    out = tmp_path / "eval"
    result = evaluate(EvaluateConfig(data=small_dataset, checkpoint=ckpt, out=out, batch_size=2, progress=False))
    assert result["model"]["model_name"] == "tiny" and result["model"]["checkpoint_sha256"]
    assert result["model"]["training"]["epoch"] == 3 and result["data"]["frame"] == "world"
    assert json.loads((out / "metrics.json").read_text())["model"]["model_config"]["num_points"] == 256
    completer = Completer(model)  # same rules: resample 2048 -> 256, network frame, model, inverse map
    for r in result["samples"]:
        want = hand_metrics(small_dataset / r["path"], lambda s: completer(s["partial"], s["rgb"]))
        for k in METRICS:
            assert r[k] == pytest.approx(want[k], rel=1e-4, abs=1e-9), k
        assert math.isfinite(r["cd_ref_x1e3"]) and 0.0 <= r["fscore@5mm"] <= 1.0


@pytest.mark.ycb
def test_bad_inputs_exit_cleanly(small_dataset, tmp_path, capsys):
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    text = tmp_path / "notes.pt"
    text.write_text("hello")
    cases = [
        (["--checkpoint", str(tmp_path / "missing.pt"), "--data", str(small_dataset)], "checkpoint not found"),
        (["--checkpoint", str(foreign), "--data", str(small_dataset)], "not an hgac checkpoint"),
        (["--checkpoint", str(text), "--data", str(small_dataset)], "cannot read checkpoint"),
        (["--model", "oracle", "--data", str(tmp_path / "nodata")], "does not exist"),
        (["--model", "oracle", "--data", str(tmp_path)], "not a dataset"),
        (["--model", "oracle", "--data", str(small_dataset), "--objects", "025_mug"], "not in dataset"),
        # an --out that cannot be written (here: under a file; read-only and full disks are OSErrors too)
        (["--model", "partial", "--data", str(small_dataset), "--out", str(text / "eval")], "notes.pt"),
    ]
    for argv, message in cases:
        assert main([*argv, "--no-progress"]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and "Traceback" not in err, err
    with pytest.raises(SystemExit) as exc:  # neither / both of --checkpoint and --model: usage error
        main(["--data", str(small_dataset)])
    assert exc.value.code == 2
    with pytest.raises(ValueError, match="exactly one"):
        EvaluateConfig(data=small_dataset)


@pytest.mark.ycb
def test_cli_subprocess_exit_code(small_dataset, tmp_path):
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.run([sys.executable, "-m", "hgac.evaluate", "--checkpoint", str(tmp_path / "none.pt"),
                           "--data", str(small_dataset)], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2 and "error: checkpoint not found" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_model_label_names_the_overrides_of_a_run():
    from hgac.evaluate import _model_label

    assert _model_label("hgacnet-cpu", {}) == "hgacnet-cpu"
    assert _model_label("hgacnet-cpu", {"train_config": {"model_overrides": {}}}) == "hgacnet-cpu"
    label = _model_label("hgacnet-cpu", {"train_config": {"model_overrides": {"use_local": False, "k": 8}}})
    assert label == "hgacnet-cpu + k=8, use_local=False"


def test_resample_ceiling_scores_a_perfect_completion_below_one(small_dataset, tmp_path, capsys):
    """The true surface drawn again scores near, but not at, the ideal: the ceiling models are read against."""
    import json

    from sim.ceiling import main as ceiling

    assert ceiling(["--data", str(small_dataset), "--split", "all", "--out", str(tmp_path / "c"), "--no-progress"]) == 0
    result = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert result["model"]["baseline"] == "resample"
    mean = result["aggregates"]["overall"]["mean"]
    assert mean["fscore@5mm"] > 0.95 and 0.5 < mean["cd_mm2"] < 50  # a 2048-point draw is mm apart, not 0
    assert mean["fscore_ref@0.001"] < 0.99 and mean["cd_ref_x1e3"] > 0.1
    partial = evaluate(EvaluateConfig(data=small_dataset, model="partial", split="all", progress=False))
    assert mean["cd_mm2"] < partial["aggregates"]["overall"]["mean"]["cd_mm2"] / 5
    # hgac.evaluate itself points to the command, since hgac does not read meshes
    assert main(["--model", "resample", "--data", str(small_dataset), "--no-progress"]) == 2
    assert "python -m sim.ceiling" in capsys.readouterr().err


def test_per_object_checkpoints_complete_each_object_with_its_own_model(small_dataset, tmp_path):
    """``--checkpoint 'RUN/{object}/last.pt'`` (an ``hgac.train --per-object`` run): every sample is scored as the
    single-checkpoint evaluation of its own object's model scores it, also in batches that span two objects."""
    run = tmp_path / "run"
    for seed, key in enumerate(sorted(SMALL_SPLITS)):
        model = create_model("hgacnet", seed=seed, **TINY).eval()
        save_checkpoint(run / key / "last.pt", model, model.config.to_dict(), model_name="tiny",
                        training={"step": 10 + seed, "frame": "world"})
    template = run / "{object}" / "last.pt"
    result = evaluate(EvaluateConfig(data=small_dataset, checkpoint=template, split="all", batch_size=3,
                                     progress=False))
    assert result["model"]["model_label"] == "per-object tiny"
    assert set(result["model"]["per_object"]) == set(SMALL_SPLITS)
    assert result["model"]["per_object"]["061_foam_brick"]["training"]["step"] == 10 + sorted(SMALL_SPLITS).index(
        "061_foam_brick")
    keys = [r["object_key"] for r in result["samples"]]
    assert any(len(set(keys[i:i + 3])) > 1 for i in range(0, len(keys), 3))  # a batch with two objects' samples
    for key in SMALL_SPLITS:
        alone = evaluate(EvaluateConfig(data=small_dataset, checkpoint=run / key / "last.pt", split="all",
                                        objects=(key,), batch_size=3, progress=False))
        mine = [r for r in result["samples"] if r["object_key"] == key]
        assert [r["sample_index"] for r in mine] == [r["sample_index"] for r in alone["samples"]]
        for a, b in zip(mine, alone["samples"], strict=True):
            for k in METRICS:
                assert a[k] == pytest.approx(b[k], rel=1e-6, abs=1e-12), (key, k)
    other = evaluate(EvaluateConfig(data=small_dataset, checkpoint=run / "061_foam_brick" / "last.pt", split="all",
                                    batch_size=3, progress=False))  # one model for all: other numbers
    assert any(a["cd_mm2"] != pytest.approx(b["cd_mm2"], rel=1e-6)
               for a, b in zip(result["samples"], other["samples"], strict=True) if a["object_key"] != "061_foam_brick")


@pytest.mark.ycb
def test_per_object_checkpoint_errors_name_the_object(small_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    model = create_model("hgacnet", seed=0, **TINY).eval()
    for key in ("061_foam_brick", "009_gelatin_box"):
        save_checkpoint(run / key / "last.pt", model, model.config.to_dict(), model_name="tiny",
                        training={"frame": "world"})
    argv = ["--data", str(small_dataset), "--no-progress", "--split", "all"]
    assert main(["--checkpoint", str(run / "{object}" / "last.pt"), *argv]) == 2
    err = capsys.readouterr().err
    assert "object 004_sugar_box: checkpoint not found" in err and "Traceback" not in err, err
    assert "pass --object-split known" in err  # a run of the known objects only: how to leave the others out
    result = evaluate(EvaluateConfig(data=small_dataset, checkpoint=run / "{object}" / "last.pt", split="all",
                                     object_split="known", progress=False))
    assert {r["object_key"] for r in result["samples"]} == {"061_foam_brick", "009_gelatin_box"}
    assert result["model"]["checkpoint"] == str((run / "{object}" / "last.pt").resolve())
    assert main(["--checkpoint", str(run), *argv]) == 2  # the run folder itself: say how to name its checkpoints
    assert f"--checkpoint '{run}/{{object}}/last.pt'" in capsys.readouterr().err
    save_checkpoint(run / "004_sugar_box" / "last.pt", model, model.config.to_dict(), model_name="tiny",
                    training={})  # no frame recorded: the world frame, as for a single checkpoint
    assert main(["--checkpoint", str(run / "{object}" / "last.pt"), *argv]) == 0
    capsys.readouterr()
    save_checkpoint(run / "004_sugar_box" / "last.pt", model, model.config.to_dict(), model_name="tiny",
                    training={"frame": "camera"})
    assert main(["--checkpoint", str(run / "{object}" / "last.pt"), *argv]) == 2
    assert "different frames" in capsys.readouterr().err
    assert main(["--checkpoint", str(run / "{object}" / "last.pt"), *argv, "--objects", "061_foam_brick",
                 "009_gelatin_box"]) == 0
