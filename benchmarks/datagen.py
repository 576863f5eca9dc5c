"""Data-generation throughput against the pure render time of the same views.

    python -m benchmarks.datagen [--objects KEY ...] [--samples N] [--json FILE]

For each sample the generator's full cost (settling, occluder search, rendering, noise,
back-projection, resampling, ground-truth sampling, compressed write) is timed, then the scene,
still in that sample's state, is rendered again (RGB + depth + segmentation, the images a sample
needs): the render-only floor of the same view. Both are measured in this one run, side by
side. Scene compilation, paid once per object, is reported apart.
"""

from __future__ import annotations

import argparse
import io
import json
import time
from pathlib import Path

import numpy as np


def run(objects: list[str], samples: int) -> dict:
    from sim.assets import load_catalog
    from sim.generate import GenerateConfig, SampleTask, SampleWriter, occluder_pool

    catalog = load_catalog()
    config = GenerateConfig(out=Path("unused"), objects=tuple(objects), samples_per_object=samples)
    writer = SampleWriter(config)
    rows = []
    for key in objects:
        ci = catalog.index(key)
        pool = occluder_pool(config, ci, catalog.keys)
        t0 = time.perf_counter()
        scene, renderer = writer.scene_for(SampleTask(key, ci, 0, pool))
        renderer.rgb(), renderer.depth(), renderer.segmentation()  # GL warm-up (texture upload)
        compile_s = time.perf_counter() - t0
        gen, floor = [], []
        for i in range(samples):
            t0 = time.perf_counter()
            sample = writer.make_sample(SampleTask(key, ci, i, pool))
            np.savez_compressed(io.BytesIO(), **sample)  # the write, minus the disk
            gen.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            renderer.rgb(), renderer.depth(), renderer.segmentation()
            floor.append(time.perf_counter() - t0)
        rows.append({"object": key, "compile_s": compile_s, "generate_s": float(np.median(gen)),
                     "render_floor_s": float(np.median(floor)), "generate_mean_s": float(np.mean(gen)),
                     "render_floor_mean_s": float(np.mean(floor))})
    writer.close()
    total_gen = sum(r["generate_mean_s"] for r in rows) * samples
    total_floor = sum(r["render_floor_mean_s"] for r in rows) * samples
    return {"rows": rows, "samples_per_s": len(objects) * samples / total_gen,
            "render_floor_samples_per_s": len(objects) * samples / total_floor,
            "ratio_generate_over_render": total_gen / total_floor}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.datagen", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", nargs="*", default=["003_cracker_box", "006_mustard_bottle", "025_mug",
                                                     "035_power_drill", "011_banana"])
    p.add_argument("--samples", type=int, default=10)
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    a = p.parse_args(argv)
    res = run(a.objects, a.samples)
    print(f"{'object':<24}{'compile s':>10}{'generate ms':>13}{'render ms':>11}{'ratio':>8}")
    for r in res["rows"]:
        print(f"{r['object']:<24}{r['compile_s']:>10.2f}{r['generate_s'] * 1e3:>13.1f}"
              f"{r['render_floor_s'] * 1e3:>11.1f}{r['generate_s'] / r['render_floor_s']:>8.1f}")
    print(f"generation: {res['samples_per_s']:.2f} samples/s; render-only floor of the same views: "
          f"{res['render_floor_samples_per_s']:.2f} samples/s; ratio {res['ratio_generate_over_render']:.1f}x")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
