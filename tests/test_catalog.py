import json

import pytest

from sim.assets import load_catalog
from sim.assets.catalog import _parse


def test_catalog_has_the_21_ycb_video_objects_with_the_paper_split():
    cat = load_catalog()
    assert len(cat) == 21
    unknown = {e.key for e in cat if e.split == "unknown"}
    assert unknown == {"004_sugar_box", "007_tuna_fish_can", "052_extra_large_clamp"}
    assert sum(e.split == "known" for e in cat) == 18
    assert all(0.01 < e.mass_kg < 1.5 for e in cat)
    assert cat.get("025_mug").mass_kg == pytest.approx(0.118)
    assert cat.get("035_power_drill").mass_kg == pytest.approx(0.895)


def test_lookup_by_key_name_or_id_and_stable_index():
    cat = load_catalog()
    assert cat.get("mug") is cat.get("025") is cat["025_mug"]
    assert cat.index("002_master_chef_can") == 0
    assert cat.index("061_foam_brick") == 20
    with pytest.raises(KeyError, match="unknown YCB object 'teapot'"):
        cat.get("teapot")


def test_malformed_catalog_is_rejected_with_the_reason():
    good = {"objects": [{"id": "1", "name": "a", "mass_kg": 0.1, "split": "known"}]}
    assert len(_parse(good, "x")) == 1
    bad_split = json.loads(json.dumps(good))
    bad_split["objects"][0]["split"] = "seen"
    with pytest.raises(ValueError, match="split 'seen'"):
        _parse(bad_split, "x")
    with pytest.raises(ValueError, match="malformed"):
        _parse({"objects": [{"id": "1"}]}, "x")
