"""``python -m sim.generate --scene packed|pile``: one sample per object seen, occluded by its neighbours, in the
dataset format the reader reads unchanged; seeded, resumable and the same bytes for any number of workers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hgac.data import YCBCompleteDataset, load_sample
from sim.generate import GenerateConfig, generate, main, scene_marker

pytestmark = pytest.mark.ycb

POOL = ("005_tomato_soup_can", "009_gelatin_box", "025_mug", "061_foam_brick", "010_potted_meat_can")


def _config(out, scene="pile", workers=1, scenes=2) -> GenerateConfig:
    return GenerateConfig(out=out, objects=POOL, scene=scene, scene_objects=3, scenes=scenes, workers=workers,
                          camera_height=240, camera_width=320)


def _files(root) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
            and p.name != ".lock"}


def test_clutter_samples_are_per_object_read_unchanged_and_resume_to_the_same_bytes(ycb_all, tmp_path):
    one = _config(tmp_path / "one")
    paths = generate(one, progress=False)
    markers = [json.loads(scene_marker(one.out, s).read_text()) for s in range(2)]
    assert len(paths) == sum(len(m) for m in markers) >= 2
    for s, keys in enumerate(markers):  # scene s is sample s of each object it showed
        assert len(set(keys)) == len(keys) <= 3
        for key in keys:
            z = load_sample(one.out / "samples" / key / f"{s:05d}.npz")
            assert str(z["scene"]) == "pile" and int(z["scene_index"]) == s == int(z["sample_index"])
            i = int(z["scene_object"])
            assert str(z["scene_object_keys"][i]) == key == str(z["object_key"])
            assert z["scene_object_poses"].shape == (3, 7)
            np.testing.assert_allclose(z["scene_object_poses"][i, :3], z["T_world_object"][:3, 3], atol=1e-9)
            assert z["partial"].shape == z["complete"].shape == (2048, 3) and z["rgb"].shape == (224, 224, 3)
            assert int(z["n_visible_points"]) >= 256 and 0.0 <= float(z["occlusion_ratio"]) < 1.0
            # the partial cloud lies on the object: near its complete cloud
            d = np.linalg.norm(z["partial"][:200, None] - z["complete"][None], axis=2).min(axis=1)
            assert np.median(d) < 0.005
    ds = YCBCompleteDataset(one.out, split="all")  # the reader, unchanged
    assert len(ds) == len(paths)
    ds.check()
    assert ds[0]["partial"].shape == (2048, 3)

    two = _config(tmp_path / "two", workers=2)
    generate(two, progress=False)
    assert _files(two.out) == _files(one.out)

    # a killed run: a scene without its marker is made again, its samples the same bytes
    before = _files(one.out)
    key = markers[1][0]
    scene_marker(one.out, 1).unlink()
    (one.out / "samples" / key / "00001.npz").unlink()
    generate(one, progress=False)
    assert _files(one.out) == before


def test_bad_clutter_settings_are_refused(ycb_all, tmp_path, capsys):
    with pytest.raises(ValueError, match="--samples-per-object: not with --scene packed"):
        GenerateConfig(out=tmp_path, scene="packed", samples_per_object=3)
    with pytest.raises(ValueError, match="--scenes is for clutter datasets"):
        GenerateConfig(out=tmp_path, scenes=3)
    # the single default records no scene field: its dataset.json keeps its bytes
    assert "scene" not in GenerateConfig(out=tmp_path).identity()
    assert main(["--out", str(tmp_path / "x"), "--scene", "packed", "--scene-objects", "3", "--objects", "025_mug",
                 "061_foam_brick", "--no-progress"]) == 2
    assert "holds 2 objects, fewer than the 3" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_vgns_view_gives_samples_of_the_view_that_sees_most(ycb_all, tmp_path):
    config = GenerateConfig(out=tmp_path / "vgn", objects=POOL, scene="packed", scene_objects=3, scenes=1,
                            clutter_view="vgn", camera_height=120, camera_width=160)
    paths = generate(config, progress=False)
    assert paths and len(YCBCompleteDataset(config.out, split="all")) == len(paths)
    for path in paths:
        z = load_sample(path)
        assert float(z["camera_elevation_deg"]) == 60.0 and float(z["camera_azimuth_deg"]) % 60.0 == 0.0
        cam = z["T_world_camera"][:3, 3]  # the pose recorded is the camera the crop was cut from
        az = np.degrees(np.arctan2(cam[1], cam[0])) % 360.0
        assert az == pytest.approx(float(z["camera_azimuth_deg"]) % 360.0, abs=1e-6)
    assert json.loads((config.out / "dataset.json").read_text())["generator"]["clutter_view"] == "vgn"
