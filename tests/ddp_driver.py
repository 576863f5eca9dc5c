"""Runs several ``python -m hgac.train`` command lines, one after the other, in ONE torchrun job (for
tests/test_distributed.py: one job start instead of one per command, the imports take ~10 s per process here).

    python -m torch.distributed.run --nproc-per-node 2 ... tests/ddp_driver.py RUNS.json

``RUNS.json``: a JSON list of argument lists; each goes to :func:`hgac.train.main`, exactly what
``torchrun -m hgac.train ARGS`` runs (the first one reads RANK / WORLD_SIZE / LOCAL_RANK and joins the process
group, the later ones find it joined).
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path


def run(runs_file: str) -> None:
    from hgac.train import main

    for argv in json.loads(Path(runs_file).read_text()):
        main(argv)


if __name__ == "__main__":
    warnings.filterwarnings("ignore", message="SwinImageEncoder: no image-encoder weights given")
    run(sys.argv[1])
