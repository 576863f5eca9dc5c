"""Inference latency and training throughput of the completion models, side by side, in one run.

    python -m benchmarks.model_speed [--models hgacnet-cpu hgacnet xmfnet-cpu] [--threads N]
                                     [--infer-runs 7] [--train-steps 3] [--train-batch 8] [--json FILE]
                                     [--compare-legacy] [--fps-index] [--device cpu|cuda] [--precision fp32|bf16]

For every model and both image paths (``live``: the frozen Swin runs on the RGB batch; ``cached``: precomputed
image tokens are passed instead, as a feature cache would):

* **inference**: batch 1, eval mode, ``torch.inference_mode``; ``--warmup`` untimed calls, then the median of
  ``--infer-runs`` timed calls (milliseconds of wall time, and of process CPU time, which sums the threads and
  is less disturbed by other jobs on a shared machine); and at ``--large-batch`` (32): one warm-up, then the
  median of ``--large-runs`` calls;
* **training**: batch ``--train-batch`` (8), train mode, forward + ``hgac.losses.total_loss`` (Chamfer + C-Loss
  where active) + backward + Adam step on the trainable parameters; ``--warmup`` untimed steps (they allocate the
  optimizer state), then ``--train-steps`` timed steps: samples/s = batch / median step time.

Inputs are random (unit-ball partial and ground-truth clouds of 2048 points, uniform RGB); weights are random
(the Swin's ``frozen-random`` fallback, which runs exactly like pretrained weights). The torch thread count
and the load average before and after are printed with the table: the machine is shared, so check the load.

``--fps-index``: the partials are resampled by exact FPS from twice as many points (as the Completer does for
larger clouds) and ``fps_index = arange(num_fps_points)`` is passed in, so the decoder skips its FPS.

``--compare-legacy``: the same measurements for the current code and for the pre-optimisation code paths
(:func:`legacy_paths`, kept here verbatim as the reference), INTERLEAVED call by call on the same model, weights
and inputs (the machine is noisy: medians of alternating calls are comparable, separate runs are not), with the
largest difference between the two outputs. ``tests/test_model.py`` checks the same equivalence at tiny sizes, against
what these paths returned (``tests/golden/model.pt``, written by ``tests/golden/make_golden.py``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

DEFAULT_MODELS = ("hgacnet-cpu", "hgacnet", "xmfnet-cpu")


# ----------------------------------------------------------------------------------- the pre-optimisation paths
# Verbatim copies of the code before the CPU-latency rewrite, patched in by legacy_paths(): the reference of
# --compare-legacy and of the golden outputs the model tests compare with. They use the same parameters (state dict
# keys unchanged), so one model runs both ways.


class _LegacyNeighbourMax(torch.autograd.Function):
    """``out[b, m, c] = max_j x[b, idx[b, m, j], c]``; saves only the arg-max rows ``[B, M, C]`` for backward."""

    @staticmethod
    def forward(ctx, x: Tensor, idx: Tensor) -> Tensor:  # type: ignore[override]
        from hgac.models.hga_encoder import gather_neighbours

        out, arg = gather_neighbours(x, idx).max(dim=2)
        ctx.save_for_backward(idx.gather(2, arg))  # source row of each maximum
        ctx.n = x.shape[1]
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:  # type: ignore[override]
        (src,) = ctx.saved_tensors
        b, _, c = grad.shape
        return grad.new_zeros(b, ctx.n, c).scatter_add_(1, src, grad), None


def _legacy_knn_graph(xyz: Tensor, k: int) -> Tensor:
    from hgac.ops import knn

    with torch.no_grad():
        _, idx = knn(xyz.detach(), xyz.detach(), k)
    return idx


def _legacy_group_stats(self, a: Tensor, nb: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
    from hgac.models.hga_encoder import gather_neighbours

    bsz, n, c = a.shape
    k = idx.shape[-1]
    shift_a, shift_n = a.detach().mean(1, keepdim=True), nb.detach().mean(1, keepdim=True)  # for precision
    a0, n0 = a - shift_a, nb - shift_n
    deg = torch.zeros(bsz, n, dtype=a.dtype, device=a.device)
    deg.scatter_add_(1, idx.reshape(bsz, -1), torch.ones(1, dtype=a.dtype, device=a.device).expand(bsz, n * k))
    deg = deg.unsqueeze(-1)  # in-degree of every point in the kNN graph
    s = gather_neighbours(n0, idx).sum(2)  # S_i
    count = n * k
    m1 = (k * a0.sum(1) + (deg * n0).sum(1)) / count  # [B, C] per-channel mean of the shifted responses
    m2 = (k * a0.square().sum(1) + 2.0 * (a0 * s).sum(1) + (deg * n0.square()).sum(1)) / count
    var_c = (m2 - m1.square()).clamp_min(0.0)
    mean_c = m1 + (shift_a + shift_n).squeeze(1)
    g = self.norm.num_groups
    mean_c, var_c = mean_c.view(bsz, g, -1), var_c.view(bsz, g, -1)
    mu = mean_c.mean(-1)
    var = (var_c + (mean_c - mu.unsqueeze(-1)).square()).mean(-1)
    return mu, var


def _legacy_gd_forward(self, xyz: Tensor, feats: Tensor, idx: Tensor | None = None) -> tuple[Tensor, Tensor]:
    if idx is None:
        idx = _legacy_knn_graph(xyz, self.k)
    a, nb = self.edge_terms(xyz, feats)
    mu, var = _legacy_group_stats(self, a, nb, idx)
    per_group = self.out_dim // self.norm.num_groups
    rstd = (var + self.norm.eps).rsqrt().repeat_interleave(per_group, dim=1)  # [B, C]
    mu = mu.repeat_interleave(per_group, dim=1)
    scale = self.norm.weight * rstd
    shift = self.norm.bias - mu * scale
    sign = torch.where(self.norm.weight.detach() < 0, -1.0, 1.0).to(a.dtype)  # max where gamma >= 0, else min
    extreme = sign * _LegacyNeighbourMax.apply(nb * sign, idx)
    out = F.leaky_relu(scale.unsqueeze(1) * (a + extreme) + shift.unsqueeze(1), self.slope)
    return out, idx


def _legacy_mscf_forward(self, global_feats, local_feats, image_tokens, global_index):
    from hgac.models.mscf import MSCFOutput

    g = self.psi_global(global_feats)
    l = self.psi_local(local_feats) if self.psi_local is not None else None
    img = None
    if self.psi_image is not None:
        if image_tokens is None or len(image_tokens) != len(self.psi_image):
            raise ValueError(f"MSCF needs {len(self.psi_image)} image token set(s)")
        img = torch.cat([psi(t) for psi, t in zip(self.psi_image, image_tokens, strict=True)], dim=1)
    sets: dict[str, tuple[Tensor, str]] = {}  # name -> (tensor, scale: g | l | I)
    if self.use_attention:
        sets["gg"] = (self.attn_global_global(g), "g")
        if l is not None:
            sets["gl"] = (self.attn_global_local(g, l), "g")
            sets["ll"] = (self.attn_local_local(l), "l")
        if img is not None:
            sets["Ig"] = (self.attn_image_global(g, img), "g")
            if l is not None:
                sets["Il"] = (self.attn_image_local(l, img), "l")
    else:
        sets["g"] = (g, "g")
        if l is not None:
            sets["l"] = (l, "l")
        if img is not None:
            sets["I"] = (img, "I")
    ordered = [sets[n] for n in self.set_names]
    if self.layout == "tokens":
        fused = torch.cat([t for t, _ in ordered], dim=1)
    else:
        n_global = g.shape[1]
        index = global_index.unsqueeze(-1).expand(-1, -1, self.latent_dim)
        cols = []
        for t, scale in ordered:
            if scale == "l":
                t = t.gather(1, index)  # the global points' own rows of the local set
            elif scale == "I":
                t = t.mean(dim=1, keepdim=True).expand(-1, n_global, -1)
            cols.append(t)
        fused = torch.cat(cols, dim=-1)
    return MSCFOutput(fused, g, img)


def _legacy_attention_forward(self, query: Tensor, context: Tensor | None = None) -> Tensor:
    q = self.norm_q(query)
    if self.cross:
        if context is None:
            raise ValueError("CrossAttention needs a context set")
        kv = self.norm_context(context)
    else:
        kv = q
    x = query + self.attn(q, kv, kv, need_weights=False)[0]
    return x + self.ffn(self.norm_ffn(x))


def _legacy_self_attention_forward(self, query: Tensor, context: Tensor | None = None) -> Tensor:
    return _legacy_attention_forward(self, query)


def _legacy_gad_score(self, feats: Tensor, idx: Tensor) -> Tensor:
    from hgac.models.hga_encoder import gather_neighbours

    w = self.score_conv.weight.flatten()  # [2C]: w_d on (f_j - f_i), w_c on f_i
    w_d, w_c = w[: self.in_dim], w[self.in_dim :]
    u = feats @ w_d  # [B, N]
    v = feats @ (w_c - w_d) + self.score_conv.bias
    return v + gather_neighbours(u.unsqueeze(-1), idx).squeeze(-1).amax(dim=-1)


def _legacy_window_attention(forward):
    """timm's Swin window attention on its default (unfused) path, whatever ``fused_attn`` the encoder set."""

    def legacy_forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        fused, self.fused_attn = self.fused_attn, False
        try:
            return forward(self, x, mask)
        finally:
            self.fused_attn = fused

    return legacy_forward


def _legacy_decoder_forward(self, tokens: Tensor, partial: Tensor, fps_index: Tensor | None = None):
    from hgac.models.decoder import DecoderOutput
    from hgac.ops import farthest_point_sample, gather_points

    coarse = torch.cat([branch(tokens) for branch in self.branches], dim=1)
    fps_index = farthest_point_sample(partial, self.n_fps)  # the old decoder always ran FPS
    kept = gather_points(partial, fps_index).to(coarse.dtype)
    return DecoderOutput(torch.cat([coarse, kept], dim=1), coarse, fps_index)


def _legacy_patches() -> list[tuple[object, str, object]]:
    from timm.models.swin_transformer import WindowAttention

    from hgac.models.decoder import AttentionDecoder
    from hgac.models.hga_encoder import GraphAttentionDownsampling, GraphDescriptor
    from hgac.models.mscf import MSCF, AttentionLayer, SelfAttention

    return [(AttentionDecoder, "forward", _legacy_decoder_forward),
            (GraphDescriptor, "forward", _legacy_gd_forward), (MSCF, "forward", _legacy_mscf_forward),
            (AttentionLayer, "forward", _legacy_attention_forward),
            (SelfAttention, "forward", _legacy_self_attention_forward),
            (GraphAttentionDownsampling, "score", _legacy_gad_score),
            (WindowAttention, "forward", _legacy_window_attention(WindowAttention.forward))]


@contextlib.contextmanager
def legacy_paths() -> Iterator[None]:
    """Run the models with the pre-optimisation code paths inside the ``with`` block (class-level patches, so
    every model instance is affected; not thread-safe). Same parameters, same outputs to float tolerance."""
    patches = _legacy_patches()
    saved = [(owner, name, owner.__dict__[name]) for owner, name, _ in patches]
    try:
        for owner, name, fn in patches:
            setattr(owner, name, fn)
        yield
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)


def _clouds(b: int, n: int, g: torch.Generator) -> torch.Tensor:
    x = torch.randn(b, n, 3, generator=g)
    return x / x.norm(dim=-1, keepdim=True).amax(dim=1, keepdim=True)


def _sync(device: torch.device | None) -> None:
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fns: dict[str, object], warmup: int, runs: int, device: torch.device | None = None
           ) -> dict[str, tuple[list[float], list[float]]]:
    """``(wall seconds, process CPU seconds)`` per call of each function, the functions called in turn
    (interleaved) ``runs`` times. CPU time sums all threads; on a shared machine it is the steadier number.
    On CUDA each call is timed to the end of its kernels (the device is synchronised before and after)."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, tuple[list[float], list[float]]] = {key: ([], []) for key in fns}
    for _ in range(runs):
        for key, fn in fns.items():
            _sync(device)
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            _sync(device)
            times[key][0].append(time.perf_counter() - t0)
            times[key][1].append(time.process_time() - c0)
    return times


def _variants(compare_legacy: bool) -> dict[str, object]:
    """Code variants to time: the current code, and the legacy paths with ``--compare-legacy``."""
    variants: dict[str, object] = {"current": contextlib.nullcontext}
    if compare_legacy:
        variants["legacy"] = legacy_paths
    return variants


def bench_model(name: str, infer_runs: int, train_steps: int, train_batch: int, warmup: int,
                compare_legacy: bool = False, fps_given: bool = False, large_batch: int = 32,
                large_runs: int = 3, device: str = "cpu", precision: str = "fp32") -> list[dict]:
    """Rows (``live`` and ``cached`` image path; per code variant with ``compare_legacy``) of one model, on
    ``device`` with the forward pass in ``precision`` (``hgac.precision.autocast``; losses in float32)."""
    from hgac.losses import total_loss
    from hgac.models import create_model, resample_partial
    from hgac.precision import autocast, outputs_to_float32

    dev = torch.device(device)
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
    if fps_given:  # partials resampled by exact FPS from twice as many points: their FPS is the index prefix
        p1, pb = (torch.stack([resample_partial(c, n) for c in _clouds(b, 2 * n, g)]) for b in (1, train_batch))
    fps_args = {b: {"fps_index": torch.arange(config.num_fps_points).expand(b, -1)} if fps_given else {}
                for b in (1, train_batch)}
    pL, rgbL = _clouds(large_batch, n, g), torch.rand(large_batch, 3, 224, 224, generator=g)
    model.to(dev)
    p1, rgb1, pb, gtb, rgbb, pL, rgbL = (t.to(dev) for t in (p1, rgb1, pb, gtb, rgbb, pL, rgbL))
    fps_args = {b: {k: v.to(dev) for k, v in a.items()} for b, a in fps_args.items()}
    uses_image = model.image_encoder is not None
    tokensL = model.image_encoder.encode(rgbL) if uses_image and large_batch else None
    tokens1 = model.image_encoder.encode(rgb1) if uses_image else None
    tokensb = model.image_encoder.encode(rgbb) if uses_image else None
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    variants = _variants(compare_legacy)

    rows = []
    for path in ("live", "cached") if uses_image else ("none",):
        def image_args(batch: int, path: str = path) -> dict:
            if path == "none":
                return {}
            if path == "live":
                return {"rgb": rgb1 if batch == 1 else rgbL if batch == large_batch else rgbb}
            return {"image_tokens": tokens1 if batch == 1 else tokensL if batch == large_batch else tokensb}

        model.eval()
        outputs = {}
        for code, ctx in variants.items():
            with ctx(), torch.inference_mode(), autocast(dev, precision):
                outputs[code] = model(p1, **image_args(1), **fps_args[1])["completion"].float()
        max_diff = max((outputs[c] - outputs["current"]).abs().max().item() for c in outputs)

        def infer(ctx, path: str = path) -> None:
            with ctx(), torch.inference_mode(), autocast(dev, precision):
                model(p1, **image_args(1, path), **fps_args[1])

        infer_s = _timed({code: (lambda c=ctx: infer(c)) for code, ctx in variants.items()}, warmup, infer_runs,
                         dev)

        def infer_large(ctx, path: str = path) -> None:
            with ctx(), torch.inference_mode(), autocast(dev, precision):
                model(pL, **image_args(large_batch, path))

        large_s = (_timed({code: (lambda c=ctx: infer_large(c)) for code, ctx in variants.items()}, 1, large_runs,
                          dev) if large_batch and not fps_given else None)
        model.train()

        def step(ctx, path: str = path) -> None:
            with ctx():
                optimizer.zero_grad(set_to_none=True)
                with autocast(dev, precision):
                    out = model(pb, **image_args(train_batch, path), **fps_args[train_batch])
                loss = total_loss(outputs_to_float32(out), gtb, config)["loss"]
                loss.backward()
                optimizer.step()

        train_s = _timed({code: (lambda c=ctx: step(c)) for code, ctx in variants.items()}, warmup, train_steps,
                         dev)
        for code in variants:
            rows.append({
                "model": name, "image": path + (" +fps_index" if fps_given else ""), "code": code,
                "device": str(dev), "precision": precision,
                "max_abs_diff_vs_current": max_diff if code != "current" else 0.0,
                "trainable_params": counts["trainable"], "frozen_params": counts["frozen"],
                "infer_b1_ms_median": 1e3 * statistics.median(infer_s[code][0]),
                "infer_b1_ms_all": [1e3 * t for t in infer_s[code][0]],
                "infer_b1_cpu_ms_median": 1e3 * statistics.median(infer_s[code][1]),
                "infer_large_batch": large_batch if large_s else None,
                "infer_large_ms_median": 1e3 * statistics.median(large_s[code][0]) if large_s else None,
                "train_batch": train_batch, "train_step_s_median": statistics.median(train_s[code][0]),
                "train_samples_per_s": train_batch / statistics.median(train_s[code][0]),
                "train_step_s_all": train_s[code][0], "train_step_cpu_s_median": statistics.median(train_s[code][1]),
            })
    return rows


def format_table(rows: list[dict]) -> str:
    b = rows[0]["train_batch"] if rows else 8
    compare = any(r.get("code", "current") != "current" for r in rows)
    code_head, code_sep = ("code | ", "---|") if compare else ("", "")
    big = next((r["infer_large_batch"] for r in rows if r.get("infer_large_batch")), None)
    big_head, big_sep = (f"inference b{big} (ms per batch / per sample) | ", "---|") if big else ("", "")
    lines = [f"| model | image | {code_head}trainable / frozen params (M) | inference b1 (ms, median) | "
             f"inference b1 CPU time (ms, median) | {big_head}training b{b} (samples/s) | training step (s, median) |",
             f"|---|---|{code_sep}---|---|---|{big_sep}---|---|"]
    for r in rows:
        code = f"{r['code']} | " if compare else ""
        large = ""
        if big:
            ms = r.get("infer_large_ms_median")
            large = f"{ms:.0f} / {ms / big:.0f} | " if ms is not None else "- | "
        lines.append(f"| {r['model']} | {r['image']} | {code}{r['trainable_params'] / 1e6:.2f} / "
                     f"{r['frozen_params'] / 1e6:.1f} | {r['infer_b1_ms_median']:.0f} | "
                     f"{r['infer_b1_cpu_ms_median']:.0f} | {large}{r['train_samples_per_s']:.2f} | "
                     f"{r['train_step_s_median']:.2f} |")
    if compare:
        diffs = ", ".join(f"{r['model']} {r['image']} {r['max_abs_diff_vs_current']:.1e}" for r in rows
                          if r["code"] != "current")
        lines.append(f"\nlargest |completion(legacy) - completion(current)| at batch 1: {diffs}")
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
    p.add_argument("--large-batch", type=int, default=32, help="also time inference at this batch (0: skip)")
    p.add_argument("--large-runs", type=int, default=3, help="timed inference calls at --large-batch (1 warm-up)")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    p.add_argument("--compare-legacy", action="store_true",
                   help="also time the pre-optimisation code paths, interleaved with the current ones")
    p.add_argument("--fps-index", action="store_true",
                   help="partials resampled by exact FPS and their fps_index passed in (the decoder skips its FPS)")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (CUDA timings wait for the kernels)")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32", help="forward pass precision")
    a = p.parse_args(argv)
    if a.device.startswith("cuda") and not torch.cuda.is_available():
        p.error(f"--device {a.device}: CUDA is not available here")
    if a.threads is not None:
        torch.set_num_threads(a.threads)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    rows = []
    for name in a.models:
        rows.extend(bench_model(name, a.infer_runs, a.train_steps, a.train_batch, a.warmup, a.compare_legacy,
                                a.fps_index, a.large_batch, a.large_runs, a.device, a.precision))
        print(f"  {name}: done ({time.perf_counter() - t0:.0f} s)", flush=True)
    load_after = os.getloadavg()
    card = torch.cuda.get_device_name(torch.device(a.device)) if a.device.startswith("cuda") else None
    info = {"device": a.device, "card": card, "precision": a.precision,
            "threads": torch.get_num_threads(), "torch": torch.__version__, "cpu_count": os.cpu_count(),
            "load_before": load_before, "load_after": load_after, "wall_s": time.perf_counter() - t0,
            "infer_runs": a.infer_runs, "train_steps": a.train_steps, "warmup": a.warmup}
    print(format_table(rows))
    print(f"device {a.device}{f' ({card})' if card else ''}, {a.precision}; "
          f"torch {info['torch']}, {info['threads']} thread(s), {info['cpu_count']} CPUs; load average (1/5/15 min) "
          f"before {'/'.join(f'{x:.2f}' for x in load_before)}, after {'/'.join(f'{x:.2f}' for x in load_after)}; "
          f"wall {info['wall_s']:.0f} s")
    if a.json:
        a.json.write_text(json.dumps({"info": info, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
