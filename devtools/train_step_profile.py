"""Where one training step's time goes, with and without the cached input geometry.

    python -m devtools.train_step_profile [--model hgacnet-cpu] [--batch-size 32] [--steps 3] [--threads 1]
                                            [--json FILE]

The step is :mod:`devtools.train_throughput`'s (the same seeded model and batch, cached image tokens): forward,
:func:`hgac.losses.total_loss`, backward, Adam. Two copies of the model take turns step by step (after one untimed
step each): ``plain`` computes its input geometry every step, ``cached`` is given it (and the loss the copied
points' nearest neighbours) from a :class:`hgac.train.geometry.GeometryCache` filled beforehand, as ``hgac.train
--geometry-cache`` serves it from the second epoch on. Besides the four phases, the parts the cache concerns are
timed inside them by wrapping the functions that do them: the decoder's FPS, each kNN graph of the encoder (by its
number of points: the first is over the input cloud, the others over the points GAD keeps), and each Chamfer
search of the loss (over the completion or over the predicted points) and the Chamfer loss in all (with the cached
neighbours, the cached variant searches only over the predicted points, inside it). Wall seconds
per step (mean over the timed steps) and their share of the plain step; the CPU seconds of the step too.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from tooling.cli import build_parser, option, parsed_fields
from tooling.provenance import environment


@contextlib.contextmanager
def _timed_parts(totals: dict[str, float]) -> Iterator[None]:
    """Wrap the geometry functions of the model and the loss so their wall time adds up in ``totals`` by part."""
    import hgac.losses as losses
    import hgac.models.decoder as decoder
    import hgac.models.hga_encoder as encoder

    def wrap(module: Any, name: str, label: Callable[..., str]) -> Callable[[], None]:
        real = getattr(module, name)

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return real(*args, **kwargs)
            finally:
                totals[label(*args)] += time.perf_counter() - t0

        setattr(module, name, timed)
        return lambda: setattr(module, name, real)

    undo = [wrap(decoder, "farthest_point_sample", lambda *a: "decoder FPS"),
            wrap(encoder, "knn_graph", lambda xyz, k: f"kNN graph of {xyz.shape[1]} points"),
            wrap(losses, "chamfer_distance", lambda pred, gt, *a: f"Chamfer search, {pred.shape[1]} output points"),
            wrap(losses, "chamfer_loss", lambda *a: "Chamfer loss in all")]
    try:
        yield
    finally:
        for u in undo:
            u()


def profile(model_name: str, batch_size: int, steps: int, overrides: dict[str, Any] | None = None
            ) -> dict[str, dict[str, float]]:
    """``{"plain": {part: s per step}, "cached": {...}}``: the phases (forward, loss, backward, adam, step, cpu) and
    the timed parts, means over ``steps`` timed steps after one untimed step each, the two variants interleaved."""
    from devtools.train_throughput import setup_training
    from hgac.losses import total_loss
    from hgac.train.geometry import GeometryCache

    model, inputs, gt = setup_training(model_name, overrides or {}, batch_size, "cached")
    variants = {}
    for name in ("plain", "cached"):
        m = copy.deepcopy(model)
        kwargs, loss_terms = {k: v for k, v in inputs.items() if k != "partial"}, {}
        if name == "cached":
            paths = [f"sample{i}" for i in range(batch_size)]
            got = GeometryCache(m).for_batch(paths, lambda: (inputs["partial"], gt), torch.device("cpu"))
            kwargs, loss_terms = {**kwargs, **got.model}, got.loss
        optimizer = torch.optim.Adam([p for p in m.parameters() if p.requires_grad], lr=1e-3)
        variants[name] = (m, kwargs, loss_terms, optimizer)
    totals = {name: collections.defaultdict(float) for name in variants}
    for i in range(steps + 1):
        for name, (m, kwargs, loss_terms, optimizer) in variants.items():
            parts: dict[str, float] = collections.defaultdict(float)
            with _timed_parts(parts):
                t0, c0 = time.perf_counter(), time.process_time()
                out = m(inputs["partial"], **kwargs)
                t1 = time.perf_counter()
                loss = total_loss({**out, **loss_terms}, gt, m.config)["loss"]
                t2 = time.perf_counter()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                t3 = time.perf_counter()
                optimizer.step()
                t4 = time.perf_counter()
            if i == 0:
                continue  # the untimed first step
            phases = {"forward": t1 - t0, "loss": t2 - t1, "backward": t3 - t2, "adam": t4 - t3, "step": t4 - t0,
                      "cpu": time.process_time() - c0}
            for key, value in {**phases, **parts}.items():
                totals[name][key] += value / steps
    return {name: dict(t) for name, t in totals.items()}


def format_table(result: dict[str, dict[str, float]]) -> str:
    """Markdown: one row per phase / part, plain and cached seconds per step and their shares of the plain step."""
    plain, cached = result["plain"], result["cached"]
    keys = ["forward", "loss", "backward", "adam", "step", "cpu"]
    keys += sorted(k for k in set(plain) | set(cached) if k not in keys)
    lines = ["| part | plain (s per step) | share of the plain step | cached (s per step) |", "|---|---|---|---|"]
    for k in keys:
        a, b = plain.get(k, 0.0), cached.get(k, 0.0)
        lines.append(f"| {k} | {a:.3f} | {100 * a / plain['step']:.1f}% | {b:.3f} |")
    return "\n".join(lines)


@dataclass(frozen=True)
class TrainStepProfileCommand:
    """The command line of a training-step profile."""

    model: str = option("hgacnet-cpu", "registered model name")
    model_overrides: dict[str, Any] = option({}, "JSON object of HGACNetConfig fields to change")
    batch_size: int = option(32, "batch size")
    steps: int = option(3, "timed steps per variant")
    threads: int = option(1, "torch threads")
    json: Path | None = option(None, "also write the results here")


def main(argv: list[str] | None = None) -> int:
    p = build_parser(TrainStepProfileCommand, "python -m devtools.train_step_profile", __doc__)
    a = TrainStepProfileCommand(**parsed_fields(TrainStepProfileCommand, p.parse_args(argv)))
    if a.steps < 1 or a.threads < 1 or a.batch_size < 2:
        p.error(f"--steps and --threads must be >= 1 and --batch-size >= 2 (C-Loss), got {a.steps}, {a.threads}, "
                f"{a.batch_size}")
    torch.set_num_threads(a.threads)
    load_before = os.getloadavg()
    result = profile(a.model, a.batch_size, a.steps, a.model_overrides)
    load_after = os.getloadavg()
    print(format_table(result))
    print(f"{a.model}, batch {a.batch_size}, {a.threads} thread(s), mean of {a.steps} steps; load average (1/5/15 min) "
          f"before {'/'.join(f'{x:.2f}' for x in load_before)}, after {'/'.join(f'{x:.2f}' for x in load_after)}")
    if a.json:
        info = {"model": a.model, "batch_size": a.batch_size, "steps": a.steps, "threads": a.threads,
                "load_before": load_before, "load_after": load_after, "environment": environment()}
        a.json.write_text(json.dumps({"info": info, "result": result}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
