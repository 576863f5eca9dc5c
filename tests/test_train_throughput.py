"""devtools.train_throughput at tiny sizes: the variants' names, that every variant trains the same seeded model
on the same batch (equal first-step losses up to its rounding), and that the 2-process DDP variant reproduces the
single-process loss. The throughput itself is measured on the real model and recorded in docs/PERFORMANCE.md."""

from __future__ import annotations

import pytest
import torch
from tiny_config import N_OUT, TINY

from devtools.train_throughput import (
    Variant,
    _slice,
    format_table,
    main,
    parse_variant,
    run_ddp,
    run_single,
    setup_training,
)
from hgac.losses import total_loss

pytestmark = pytest.mark.filterwarnings("ignore::hgac.models.image_encoder.RandomImageEncoderWarning")


def test_variant_names():
    assert parse_variant("eager-1t") == Variant("eager-1t", "eager", 1, 1)
    assert parse_variant("bf16-2t") == Variant("bf16-2t", "bf16", 2, 1)
    assert parse_variant("compile-1t") == Variant("compile-1t", "compile", 1, 1)
    assert parse_variant("ddp-2x1t") == Variant("ddp-2x1t", "ddp", 1, 2)
    assert parse_variant("geo-1t") == Variant("geo-1t", "geo", 1, 1)
    for bad in ("eager", "fast-1t", "ddp-1x1t", "eager-0t", "ddp-2x"):
        with pytest.raises(ValueError, match=bad):
            parse_variant(bad)


def test_command_line_errors(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--variants", "eager-2t"])
    assert exc.value.code == 2 and "must include eager-1t" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--variants", "eager-1t", "turbo-1t"])
    assert "unknown variant 'turbo-1t'" in capsys.readouterr().err
    for argv, message in ((["--variants", "eager-1t", "eager-1t"], "twice"), (["--warmup", "0"], "must be >= 1"),
                          (["--batch-size", "1"], "--batch-size must be >= 2"),
                          (["--json", "/nonexistent/folder/x.json"], "does not exist")):
        with pytest.raises(SystemExit):
            main(argv)
        assert message in capsys.readouterr().err, argv


def test_single_process_variants_train_the_same_model_on_the_same_batch():
    model, inputs, gt = setup_training("hgacnet-cpu", TINY, 4, "cached")
    assert set(inputs) == {"partial", "image_tokens"} and inputs["partial"].shape == (4, TINY["num_points"], 3)
    with torch.no_grad():  # the first step's loss is that of the initial weights on this batch
        out = model(inputs["partial"], image_tokens=inputs["image_tokens"])
        expected = float(total_loss(out, gt, model.config)["loss"])
    variants = [parse_variant(v) for v in ("eager-1t", "eager-2t", "bf16-1t")]
    rows = run_single(variants, model, inputs, gt, steps=2, warmup=1, progress=False)
    by = {r["variant"]: r for r in rows}
    assert list(by) == ["eager-1t", "eager-2t", "bf16-1t"]
    assert by["eager-1t"]["first_loss"] == pytest.approx(expected, rel=1e-5)
    assert by["eager-2t"]["first_loss"] == pytest.approx(expected, rel=1e-5)
    assert by["bf16-1t"]["first_loss"] == pytest.approx(expected, rel=1e-2)  # bf16 rounding, not another batch
    assert by["eager-2t"]["last_loss"] == pytest.approx(by["eager-1t"]["last_loss"], rel=1e-4)
    assert len(by["eager-1t"]["losses"]) == 3
    for r in rows:
        assert len(r["step_s_all"]) == 2 and r["samples_per_s"] == pytest.approx(4 / r["step_s_median"])
        assert r["cpu_s_per_sample"] > 0
    assert not any(p.grad is not None for p in model.parameters())  # every variant trained its own copy
    table = format_table(rows)
    assert table.count("\n") == 4 and "| eager-1t | 1 x 1 |" in table and "| 1.00 | +0.0e+00 | +0.0e+00 |" in table


def test_cached_geometry_variant_follows_eager():
    """``geo-1t`` gives the model the input geometry and the loss the copied points' nearest neighbours, found once
    (as hgac.train's geometry cache serves them): every step's loss is eager-1t's, bit for bit, after the updates
    too."""
    model, inputs, gt = setup_training("hgacnet-cpu", TINY, 4, "cached")
    rows = run_single([parse_variant("eager-1t"), parse_variant("geo-1t")], model, inputs, gt, steps=2, warmup=1,
                      progress=False)
    eager, geo = rows
    assert geo["variant"] == "geo-1t" and len(geo["losses"]) == 3
    assert geo["losses"] == eager["losses"]
    assert geo["losses"][0] != pytest.approx(geo["losses"][-1], rel=1e-3)


def test_ddp_variant_reproduces_the_single_process_training():
    """The 2-process variant (slices of 3 + 2, C-Loss over the gathered batch) ends on the single-process loss
    at step 3, after 2 updates: a wrong gradient (a missing all-reduce, a mis-scaled Chamfer share, a broken
    gather) would end elsewhere, as one fewer update does."""
    model, inputs, gt = setup_training("hgacnet-cpu", TINY, 5, "cached")
    single = run_single([parse_variant("eager-1t")], model, inputs, gt, steps=2, warmup=1, progress=False)[0]
    ddp = run_ddp(parse_variant("ddp-2x1t"), model, inputs, gt, steps=2, warmup=1)
    assert ddp["processes"] == 2 and ddp["threads"] == 1 and len(ddp["step_s_all"]) == 2
    assert len(ddp["losses"]) == len(single["losses"]) == 3
    assert ddp["first_loss"] == pytest.approx(single["first_loss"], rel=1e-5)
    assert ddp["last_loss"] == pytest.approx(single["last_loss"], rel=1e-4)
    assert single["losses"][1] != pytest.approx(single["last_loss"], rel=1e-3)  # the updates move the loss
    with pytest.raises(ValueError, match="cannot give each of 2 processes a sample"):
        run_ddp(parse_variant("ddp-2x1t"), model, _slice(inputs, 0, 1), gt[:1], steps=1, warmup=1)


def test_step_profile_times_the_cached_parts_only_where_they_run():
    """devtools.train_step_profile at tiny sizes: the plain step times the decoder's FPS, the first kNN graph and
    the completion's Chamfer search; the cached step none of them; both the Chamfer loss and the later kNN graphs
    (over the points GAD keeps)."""
    from devtools.train_step_profile import format_table, profile

    result = profile("hgacnet-cpu", 4, steps=1, overrides=TINY)
    plain, cached = result["plain"], result["cached"]
    n = TINY["num_points"]
    for key in ("decoder FPS", f"kNN graph of {n} points", f"Chamfer search, {N_OUT} output points"):
        assert plain[key] > 0 and key not in cached, key
    assert 0 < plain[f"Chamfer search, {N_OUT} output points"] < plain["Chamfer loss in all"]
    assert cached["Chamfer loss in all"] > 0
    later = f"kNN graph of {TINY['gad_points'][0]} points"
    assert plain[later] > 0 and cached[later] > 0
    for r in (plain, cached):
        assert r["step"] == pytest.approx(r["forward"] + r["loss"] + r["backward"] + r["adam"], rel=1e-6)
    table = format_table(result)
    assert "| step |" in table and "| 100.0% |" in table and table.count("\n") == len(set(plain) | set(cached)) + 1
