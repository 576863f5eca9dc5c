"""Inference latency and training throughput of the completion models, side by side, in one run.

    python -m benchmarks.model_speed [--models hgacnet-cpu hgacnet xmfnet-cpu] [--threads N]
                                     [--infer-runs 7] [--train-steps 3] [--train-batch 8] [--json FILE]

For every model and both image paths (``live``: the frozen Swin runs on the RGB batch; ``cached``: precomputed
image tokens are passed instead, as a feature cache would):

* **inference**: batch 1, eval mode, ``torch.inference_mode``; ``--warmup`` untimed calls, then the median of
  ``--infer-runs`` timed calls (milliseconds);
* **training**: batch ``--train-batch`` (8), train mode, forward + ``hgac.losses.total_loss`` (Chamfer + C-Loss
  where active) + backward + Adam step on the trainable parameters; ``--warmup`` untimed steps (they allocate the
  optimizer state), then ``--train-steps`` timed steps: samples/s = batch / median step time.

Inputs are random (unit-ball partial and ground-truth clouds of 2048 points, uniform RGB); weights are random
(the Swin's ``frozen-random`` fallback, which runs exactly like pretrained weights). The torch thread count
and the load average before and after are printed with the table: the machine is shared, so check the load.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import warnings
from pathlib import Path

import torch

DEFAULT_MODELS = ("hgacnet-cpu", "hgacnet", "xmfnet-cpu")


def _clouds(b: int, n: int, g: torch.Generator) -> torch.Tensor:
    x = torch.randn(b, n, 3, generator=g)
    return x / x.norm(dim=-1, keepdim=True).amax(dim=1, keepdim=True)


def _timed(fn, warmup: int, runs: int) -> list[float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def bench_model(name: str, infer_runs: int, train_steps: int, train_batch: int, warmup: int) -> list[dict]:
    """Rows (``live`` and ``cached`` image path) of one model."""
    from hgac.losses import total_loss
    from hgac.models import create_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # RandomImageEncoderWarning: random frozen Swin, same cost
        model = create_model(name, seed=0)
    config = model.config
    counts = model.parameter_counts()
    g = torch.Generator().manual_seed(0)
    n = config.num_points
    p1, rgb1 = _clouds(1, n, g), torch.rand(1, 3, 224, 224, generator=g)
    pb, gtb, rgbb = _clouds(train_batch, n, g), _clouds(train_batch, 2048, g), torch.rand(train_batch, 3, 224, 224,
                                                                                          generator=g)
    uses_image = model.image_encoder is not None
    tokens1 = model.image_encoder.encode(rgb1) if uses_image else None
    tokensb = model.image_encoder.encode(rgbb) if uses_image else None
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)

    rows = []
    for path in ("live", "cached") if uses_image else ("none",):
        def image_args(batch: int, path: str = path) -> dict:
            if path == "none":
                return {}
            if path == "live":
                return {"rgb": rgb1 if batch == 1 else rgbb}
            return {"image_tokens": tokens1 if batch == 1 else tokensb}

        model.eval()

        def infer() -> None:
            with torch.inference_mode():
                model(p1, **image_args(1))

        infer_s = _timed(infer, warmup, infer_runs)
        model.train()

        def step() -> None:
            optimizer.zero_grad(set_to_none=True)
            loss = total_loss(model(pb, **image_args(train_batch)), gtb, config)["loss"]
            loss.backward()
            optimizer.step()

        train_s = _timed(step, warmup, train_steps)
        rows.append({
            "model": name, "image": path, "trainable_params": counts["trainable"], "frozen_params": counts["frozen"],
            "infer_b1_ms_median": 1e3 * statistics.median(infer_s), "infer_b1_ms_all": [1e3 * t for t in infer_s],
            "train_batch": train_batch, "train_step_s_median": statistics.median(train_s),
            "train_samples_per_s": train_batch / statistics.median(train_s), "train_step_s_all": train_s,
        })
    return rows


def format_table(rows: list[dict]) -> str:
    b = rows[0]["train_batch"] if rows else 8
    lines = [f"| model | image | trainable / frozen params (M) | inference b1 (ms, median) | "
             f"training b{b} (samples/s) | training step (s, median) |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['image']} | {r['trainable_params'] / 1e6:.2f} / "
                     f"{r['frozen_params'] / 1e6:.1f} | {r['infer_b1_ms_median']:.0f} | "
                     f"{r['train_samples_per_s']:.2f} | {r['train_step_s_median']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.model_speed", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=list(DEFAULT_MODELS), help="registered model names")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    p.add_argument("--infer-runs", type=int, default=7, help="timed inference calls per row")
    p.add_argument("--train-steps", type=int, default=3, help="timed training steps per row")
    p.add_argument("--train-batch", type=int, default=8, help="training batch size")
    p.add_argument("--warmup", type=int, default=1, help="untimed calls / steps before timing")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    a = p.parse_args(argv)
    if a.threads is not None:
        torch.set_num_threads(a.threads)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    rows = []
    for name in a.models:
        rows.extend(bench_model(name, a.infer_runs, a.train_steps, a.train_batch, a.warmup))
        print(f"  {name}: done ({time.perf_counter() - t0:.0f} s)", flush=True)
    load_after = os.getloadavg()
    info = {"threads": torch.get_num_threads(), "torch": torch.__version__, "cpu_count": os.cpu_count(),
            "load_before": load_before, "load_after": load_after, "wall_s": time.perf_counter() - t0,
            "infer_runs": a.infer_runs, "train_steps": a.train_steps, "warmup": a.warmup}
    print(format_table(rows))
    print(f"torch {info['torch']}, {info['threads']} thread(s), {info['cpu_count']} CPUs; load average (1/5/15 min) "
          f"before {'/'.join(f'{x:.2f}' for x in load_before)}, after {'/'.join(f'{x:.2f}' for x in load_after)}; "
          f"wall {info['wall_s']:.0f} s")
    if a.json:
        a.json.write_text(json.dumps({"info": info, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
