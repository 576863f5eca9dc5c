"""Learning curves of ``hgac.train`` runs: validation Chamfer distance (mm^2) and the training loss's CD
against optimizer steps, one line per run, from each run's ``metrics.jsonl``.

    python -m benchmarks.learning_curves RUN [RUN ...] --out curves.png [--labels NAME ...]

Validation points are the trainer's per-epoch ``val`` records (metres, mm^2); the training curve is the
per-step CD term of the loss, in the network's normalised frame, averaged over a window of one epoch's steps.
The best validation point of each run is marked.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def read_run(run: Path) -> tuple[list[dict], list[dict]]:
    path = Path(run) / "metrics.jsonl"
    if not path.is_file():
        raise ValueError(f"{run} has no metrics.jsonl: not an hgac.train output folder")
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r.get("kind") == "train"], [r for r in rows if r.get("kind") == "val"]


def plot(runs: list[Path], out: Path, labels: list[str] | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = labels or [Path(r).name for r in runs]
    if len(labels) != len(runs):
        raise ValueError(f"{len(labels)} labels for {len(runs)} runs")
    fig, (ax_val, ax_train) = plt.subplots(1, 2, figsize=(10, 3.8))
    for run, label in zip(runs, labels, strict=True):
        train, val = read_run(run)
        if val:
            steps = [v["step"] for v in val]
            cds = [v["cd_mm2"] for v in val]
            (line,) = ax_val.plot(steps, cds, marker="o", ms=3, label=label)
            best = int(np.argmin(cds))
            ax_val.plot(steps[best], cds[best], "*", ms=11, color=line.get_color())
        if train:
            steps = np.array([t["step"] for t in train])
            cd = np.array([t["cd"] for t in train])
            per_epoch = max(1, int(np.sum([t["epoch"] == train[0]["epoch"] for t in train])))
            kernel = np.ones(per_epoch) / per_epoch
            if len(cd) >= per_epoch:
                ax_train.plot(steps[per_epoch - 1:], np.convolve(cd, kernel, mode="valid"), label=label)
    ax_val.set_xlabel("optimizer step")
    ax_val.set_ylabel("validation CD (mm$^2$, per epoch; * best)")
    ax_val.set_yscale("log")
    ax_val.legend(fontsize=8)
    ax_train.set_xlabel("optimizer step")
    ax_train.set_ylabel("training CD (network frame), epoch mean")
    ax_train.set_yscale("log")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.learning_curves", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", type=Path, nargs="+", help="hgac.train output folders")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--labels", nargs="*", default=None, help="one name per run (default: the folder names)")
    a = p.parse_args(argv)
    try:
        print(plot(a.runs, a.out, a.labels))
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
