"""Training throughput levers side by side, in one run: threads, bf16 autocast, ``torch.compile``, 2-process DDP
and the cached input geometry.

    python -m devtools.train_throughput [--model hgacnet-cpu] [--batch-size 32] [--steps 5] [--warmup 1]
                                          [--variants eager-1t eager-2t bf16-1t compile-1t ddp-2x1t geo-1t]
                                          [--image cached|live] [--model-overrides JSON] [--json FILE]

Every variant trains its own copy of ONE seeded model (the same initial weights) on the same global batches
(``--batch-size`` samples: random unit-ball partial clouds of the model's ``num_points`` and ground-truth clouds
of 2048 points, in the network frame; with ``--image cached`` the frozen encoder's tokens of random RGB images,
as the trainer's feature cache serves them), one step being what :mod:`hgac.train` does per batch: forward,
:func:`hgac.losses.total_loss`, backward, Adam step on the trainable parameters. Variants:

* ``eager-Nt``: plain eager PyTorch on N torch threads (``torch.set_num_threads``), the model computing its input
  geometry (the decoder's FPS, HGACNet's first kNN graph) every step, as ``hgac.train --no-geometry-cache`` does;
* ``geo-Nt``: eager, with that geometry and the copied input points' Chamfer neighbours found once beforehand
  (:class:`hgac.train.geometry.GeometryCache`, untimed) and given to every step, as ``hgac.train``'s default
  ``--geometry-cache`` serves them from the second epoch on;
* ``bf16-Nt``: the forward pass under :func:`hgac.precision.autocast` (``hgac.train --precision bf16``), losses in
  float32;
* ``compile-Nt``: the model wrapped in ``torch.compile`` (default mode); its first call (the compilation) is
  timed apart and not counted in the steps;
* ``ddp-PxNt``: P processes (gloo, 127.0.0.1) of N threads each, each with its contiguous slice of the global batch
  and :func:`hgac.distributed.global_batch_losses`, as ``torchrun --nproc-per-node P -m hgac.train`` runs.

The single-process variants run INTERLEAVED step by step (the machine is shared: alternating steps see the same
load), after ``--warmup`` untimed steps each. The DDP variants cannot share a process with them, so they run after
them, and ``eager-1t`` runs its steps once more right after the DDP runs (the row ``eager-1t (after DDP)``) to
show how much the load moved meanwhile. The DDP processes get the parent's model, batch and image tokens
through a file, so every variant starts from the same weights. Per variant:

* the median step's wall time and samples/s, and the ratio of samples/s to ``eager-1t``'s;
* the CPU time per sample: all threads of all the variant's processes, plus the child processes they wait for
  (``torch.compile``'s compiler workers);
* the first step's loss (the initial weights on the batch: only the forward pass's rounding differs) and the
  last step's, after ``warmup + steps - 1`` updates on the same batch. A variant that got a gradient wrong ends on
  another loss; a correct one differs from ``eager-1t`` by rounding only.

The torch and library versions, the CPU's vector ISA (:func:`tooling.provenance.environment`) and the load
average before and after are recorded with the table.
"""

from __future__ import annotations

import copy
import json
import os
import re
import resource
import socket
import statistics
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from devtools.model_speed import unit_ball_clouds
from tooling.cli import build_parser, option, parsed_fields
from tooling.provenance import environment

VARIANT = re.compile(r"^(eager|bf16|compile|geo)-(\d+)t$|^ddp-(\d+)x(\d+)t$")
DEFAULT_VARIANTS = ("eager-1t", "eager-2t", "bf16-1t", "compile-1t", "ddp-2x1t", "geo-1t")


@dataclass(frozen=True)
class Variant:
    """One way of running a training step: ``kind`` (eager / bf16 / compile / geo / ddp), ``threads`` per process and
    ``processes``."""

    name: str
    kind: str
    threads: int
    processes: int = 1


def parse_variant(name: str) -> Variant:
    """``eager-1t``, ``bf16-2t``, ``compile-1t``, ``geo-1t``, ``ddp-2x1t`` ... as a :class:`Variant`.

    Raises:
        ValueError: a name of another form, or zero threads / fewer than 2 DDP processes.
    """
    m = VARIANT.match(name)
    if m is None:
        raise ValueError(f"unknown variant {name!r}: expected eager-Nt, bf16-Nt, compile-Nt, geo-Nt or ddp-PxNt "
                         "(e.g. eager-1t, ddp-2x1t)")
    if m.group(1):
        variant = Variant(name, m.group(1), int(m.group(2)))
    else:
        variant = Variant(name, "ddp", int(m.group(4)), int(m.group(3)))
        if variant.processes < 2:
            raise ValueError(f"variant {name!r}: DDP needs at least 2 processes")
    if variant.threads < 1:
        raise ValueError(f"variant {name!r}: at least 1 thread")
    return variant


def setup_training(model_name: str, overrides: dict[str, Any], batch_size: int, image: str, seed: int = 0
           ) -> tuple[torch.nn.Module, dict[str, Any], torch.Tensor]:
    """The seeded model (train mode) and the global batch: ``(model, inputs, gt)``; ``inputs`` are the model's
    keyword arguments besides the partial cloud, which is ``inputs["partial"]``."""
    from hgac.models import create_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # RandomImageEncoderWarning: a random frozen Swin costs what a trained one does
        model = create_model(model_name, seed=seed, **overrides)
    g = torch.Generator().manual_seed(seed)
    partial = unit_ball_clouds(batch_size, model.config.num_points, g)
    gt = unit_ball_clouds(batch_size, 2048, g)
    inputs: dict[str, Any] = {"partial": partial}
    if model.image_encoder is not None:
        rgb = torch.rand(batch_size, 3, 224, 224, generator=g)
        if image == "cached":
            with torch.no_grad():
                inputs["image_tokens"] = tuple(t.detach() for t in model.image_encoder.encode(rgb))
        else:
            inputs["rgb"] = rgb
    return model.train(), inputs, gt


def _slice(inputs: dict[str, Any], lo: int, hi: int) -> dict[str, Any]:
    """Samples ``lo:hi`` of every input (image tokens: of every stage)."""
    out: dict[str, Any] = {}
    for key, value in inputs.items():
        out[key] = tuple(t[lo:hi] for t in value) if isinstance(value, tuple) else value[lo:hi]
    return out


class _Stepper:
    """One variant's model copy, optimizer and step function (single process)."""

    def __init__(self, variant: Variant, model: torch.nn.Module, inputs: dict[str, Any], gt: torch.Tensor
                 ) -> None:
        from hgac.losses import total_loss
        from hgac.precision import autocast, outputs_to_float32

        self.variant, self.model = variant, copy.deepcopy(model)
        self.net = torch.compile(self.model) if variant.kind == "compile" else self.model
        self.optimizer = torch.optim.Adam([p for p in self.model.parameters() if p.requires_grad], lr=1e-3)
        precision = "bf16" if variant.kind == "bf16" else "fp32"
        kwargs = {k: v for k, v in inputs.items() if k != "partial"}
        loss_terms: dict[str, torch.Tensor] = {}
        if variant.kind == "geo":  # computed once (untimed), as the trainer's geometry cache does
            from hgac.train.geometry import GeometryCache

            paths = [f"sample{i}" for i in range(gt.shape[0])]
            cached = GeometryCache(self.model).for_batch(paths, lambda: (inputs["partial"], gt), torch.device("cpu"))
            kwargs.update(cached.model)
            loss_terms = cached.loss

        def step() -> float:
            self.optimizer.zero_grad(set_to_none=True)
            with autocast("cpu", precision):
                out = self.net(inputs["partial"], **kwargs)
            loss = total_loss({**outputs_to_float32(out), **loss_terms}, gt, self.model.config)["loss"]
            loss.backward()
            self.optimizer.step()
            return float(loss.detach())

        self.step = step

    def timed(self) -> tuple[float, float, float]:
        """``(wall s, CPU s, loss)`` of one step on this variant's thread count; CPU: this process's threads and
        the child processes it waited for."""
        torch.set_num_threads(self.variant.threads)
        t0, c0 = time.perf_counter(), _cpu_seconds()
        loss = self.step()
        return time.perf_counter() - t0, _cpu_seconds() - c0, loss


def _cpu_seconds() -> float:
    """CPU time of this process (all threads) plus that of its finished child processes, in seconds."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def _row(variant: str, processes: int, threads: int, batch: int, walls: list[float], cpus: list[float],
         losses: list[float], **extra: Any) -> dict[str, Any]:
    """One table row: the timed steps' ``walls`` and ``cpus`` (seconds) and every step's loss (untimed included)."""
    wall = statistics.median(walls)
    return {"variant": variant, "processes": processes, "threads": threads, "batch": batch,
            "step_s_median": wall, "step_s_all": walls, "samples_per_s": batch / wall,
            "cpu_s_per_sample": statistics.median(cpus) / batch, "first_loss": losses[0], "last_loss": losses[-1],
            "losses": losses, **extra}


def run_single(variants: list[Variant], model: torch.nn.Module, inputs: dict[str, Any], gt: torch.Tensor,
               steps: int, warmup: int, progress: bool = True) -> list[dict[str, Any]]:
    """The single-process variants, interleaved step by step; the first (untimed) step's loss and, for a compiled
    variant, the first call's wall and CPU time (the compilation) in its row."""
    if warmup < 1:
        raise ValueError(f"warmup must be >= 1 (the first, untimed step holds a compilation), got {warmup}")
    batch = gt.shape[0]
    steppers = [_Stepper(v, model, inputs, gt) for v in variants]
    first: dict[str, tuple[float, float]] = {}
    losses: dict[str, list[float]] = {s.variant.name: [] for s in steppers}
    for i in range(warmup):
        for s in steppers:
            wall, cpu, loss = s.timed()
            losses[s.variant.name].append(loss)
            if i == 0:
                first[s.variant.name] = (wall, cpu)
                if progress:
                    print(f"  {s.variant.name}: first step {wall:.1f} s", flush=True)
    times: dict[str, tuple[list[float], list[float]]] = {s.variant.name: ([], []) for s in steppers}
    for _ in range(steps):
        for s in steppers:
            wall, cpu, loss = s.timed()
            times[s.variant.name][0].append(wall)
            times[s.variant.name][1].append(cpu)
            losses[s.variant.name].append(loss)
    rows = []
    for s in steppers:
        v = s.variant
        extra = ({"compile_first_call_s": first[v.name][0], "compile_first_call_cpu_s": first[v.name][1]}
                 if v.kind == "compile" else {})
        rows.append(_row(v.name, 1, v.threads, batch, *times[v.name], losses[v.name], **extra))
    return rows


def _free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (the DDP rendezvous)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, threads: int, steps: int, warmup: int, out_dir: str) -> None:
    """One rank of a DDP variant (started by :func:`run_ddp`): trains the model of ``OUT_DIR/setup.pt`` on its
    slice of the batch there and writes ``rank<r>.json`` with its step times and the global-batch losses."""
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(threads)
    from hgac.distributed import global_batch_losses, init_distributed, shard_sizes, wrap_model

    ctx = init_distributed("cpu")
    assert ctx is not None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model, inputs, gt = torch.load(Path(out_dir, "setup.pt"), weights_only=False)
    sizes = shard_sizes(gt.shape[0], world)
    lo = sum(sizes[:rank])
    local, local_gt = _slice(inputs, lo, lo + sizes[rank]), gt[lo:lo + sizes[rank]]
    net = wrap_model(model, ctx)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    kwargs = {k: v for k, v in local.items() if k != "partial"}
    walls, cpus, losses = [], [], []
    for _ in range(warmup + steps):
        ctx.barrier()
        t0, c0 = time.perf_counter(), _cpu_seconds()
        optimizer.zero_grad(set_to_none=True)
        out = net(local["partial"], **kwargs)
        loss, values = global_batch_losses(out, local_gt, model.config, ctx, sizes)
        loss.backward()
        optimizer.step()
        walls.append(time.perf_counter() - t0)
        cpus.append(_cpu_seconds() - c0)
        losses.append(values["loss"])
    Path(out_dir, f"rank{rank}.json").write_text(json.dumps({"walls": walls, "cpus": cpus, "losses": losses}))
    ctx.close()


def run_ddp(variant: Variant, model: torch.nn.Module, inputs: dict[str, Any], gt: torch.Tensor, steps: int,
            warmup: int) -> dict[str, Any]:
    """A DDP variant in ``variant.processes`` fresh processes, each given ``model`` (its initial weights), ``inputs``
    and ``gt`` through a file: rank 0's median step wall time, the CPU time per sample summed over the ranks, and
    the global-batch losses.

    Raises:
        ValueError: a batch smaller than the number of processes (a rank would get no sample).
    """
    import torch.multiprocessing as mp

    if gt.shape[0] < variant.processes:
        raise ValueError(f"{variant.name}: a batch of {gt.shape[0]} cannot give each of {variant.processes} "
                         "processes a sample")
    with tempfile.TemporaryDirectory() as tmp:
        torch.save((model, inputs, gt), Path(tmp, "setup.pt"))
        mp.start_processes(_ddp_worker, nprocs=variant.processes, start_method="spawn",
                           args=(variant.processes, _free_port(), variant.threads, steps, warmup, tmp))
        ranks = [json.loads(Path(tmp, f"rank{r}.json").read_text()) for r in range(variant.processes)]
    walls = ranks[0]["walls"][warmup:]
    cpus = [sum(r["cpus"][i] for r in ranks) for i in range(warmup, warmup + steps)]
    return _row(variant.name, variant.processes, variant.threads, gt.shape[0], walls, cpus, ranks[0]["losses"])


def format_table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of the rows, ratios and loss differences against the ``eager-1t`` row."""
    base = next(r for r in rows if r["variant"] == "eager-1t")
    lines = ["| variant | processes x threads | step (s, median) | samples/s | CPU s per sample | "
             "samples/s vs eager-1t | first-step loss - eager-1t's | last-step loss - eager-1t's |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        note = (f" (compilation: {r['compile_first_call_s']:.0f} s wall, {r['compile_first_call_cpu_s']:.0f} s CPU)"
                if "compile_first_call_s" in r else "")
        ratio, first = r["samples_per_s"] / base["samples_per_s"], r["first_loss"] - base["first_loss"]
        last = r["last_loss"] - base["last_loss"]
        lines.append(f"| {r['variant']}{note} | {r['processes']} x {r['threads']} | {r['step_s_median']:.2f} | "
                     f"{r['samples_per_s']:.2f} | {r['cpu_s_per_sample']:.3f} | {ratio:.2f} | {first:+.1e} | "
                     f"{last:+.1e} |")
    return "\n".join(lines)


@dataclass(frozen=True)
class TrainThroughputCommand:
    """The command line of a training-throughput run."""

    model: str = option("hgacnet-cpu", "registered model name")
    model_overrides: dict[str, Any] = option({}, "JSON object of HGACNetConfig fields to change (as for hgac.train)")
    batch_size: int = option(32, "global batch (split over the processes of a DDP variant)")
    steps: int = option(5, "timed steps per variant")
    warmup: int = option(1, "untimed steps per variant before timing (at least 1: it holds a compiled variant's "
                         "compilation)")
    variants: tuple[str, ...] = option(DEFAULT_VARIANTS, "eager-Nt, bf16-Nt, compile-Nt, geo-Nt, ddp-PxNt")
    image: str = option("cached", "image path of an image model: cached tokens (as the feature cache) or the live "
                        "frozen Swin", choices=("cached", "live"))
    json: Path | None = option(None, "also write the results here")


def main(argv: list[str] | None = None) -> int:
    p = build_parser(TrainThroughputCommand, "python -m devtools.train_throughput", __doc__)
    a = TrainThroughputCommand(**parsed_fields(TrainThroughputCommand, p.parse_args(argv)))
    try:
        variants = [parse_variant(v) for v in a.variants]
    except ValueError as exc:
        p.error(str(exc))
    if "eager-1t" not in a.variants:
        p.error("--variants must include eager-1t, the baseline of the ratios")
    if len(set(a.variants)) != len(a.variants):
        p.error(f"--variants names a variant twice: {' '.join(a.variants)}")
    if a.steps < 1 or a.warmup < 1:
        p.error(f"--steps and --warmup must be >= 1, got {a.steps} and {a.warmup}")
    most = max(v.processes for v in variants)
    if a.batch_size < max(2, most):
        p.error(f"--batch-size must be >= 2 (C-Loss contrasts the samples of a batch) and >= the processes of a DDP "
                f"variant ({most}), got {a.batch_size}")
    if a.json is not None and not a.json.parent.is_dir():
        p.error(f"--json {a.json}: folder {a.json.parent} does not exist")
    load_before, t0 = os.getloadavg(), time.perf_counter()
    model, inputs, gt = setup_training(a.model, a.model_overrides, a.batch_size, a.image)
    single = [v for v in variants if v.kind != "ddp"]
    rows = run_single(single, model, inputs, gt, a.steps, a.warmup)
    ddp = [v for v in variants if v.kind == "ddp"]
    for v in ddp:
        rows.append(run_ddp(v, model, inputs, gt, a.steps, a.warmup))
        print(f"  {v.name}: done ({time.perf_counter() - t0:.0f} s)", flush=True)
    if ddp:  # the baseline again, to show how the load moved while the DDP processes ran
        after = run_single([parse_variant("eager-1t")], model, inputs, gt, a.steps, a.warmup, progress=False)[0]
        rows.append({**after, "variant": "eager-1t (after DDP)"})
    load_after = os.getloadavg()
    info = {"model": a.model, "model_overrides": a.model_overrides, "image": a.image, "batch_size": a.batch_size,
            "variants": list(a.variants), "torch": torch.__version__, "cpu_count": os.cpu_count(),
            "environment": environment(), "load_before": load_before, "load_after": load_after,
            "wall_s": time.perf_counter() - t0, "steps": a.steps, "warmup": a.warmup}
    print(format_table(rows))
    print(f"{a.model} ({a.image} image tokens), batch {a.batch_size}; torch {info['torch']}, {info['cpu_count']} CPUs; "
          f"load average (1/5/15 min) before {'/'.join(f'{x:.2f}' for x in load_before)}, after "
          f"{'/'.join(f'{x:.2f}' for x in load_after)}; wall {info['wall_s']:.0f} s")
    if a.json:
        a.json.write_text(json.dumps({"info": info, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
