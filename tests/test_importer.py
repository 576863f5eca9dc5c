"""The importer on small synthetic meshes in the official YCB layout (fast; no real scans needed)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from sim.assets import AssetError, CatalogEntry, ImportConfig, import_object
from sim.assets.__main__ import main as assets_main
from sim.assets.install import install_objects

BOX = CatalogEntry(id="900", name="test_box", mass_kg=0.5, split="known")
EXTENTS = np.array([0.10, 0.06, 0.04])
OFFSET = np.array([0.2, -0.1, 0.05])  # the OBJ origin is not the centre of mass
FAST = ImportConfig(texture_size=64, coacd_mcts_iterations=20, coacd_preprocess_resolution=20)


def write_object(root, entry=BOX, mesh=None, texture_size=256, texture_ext="jpg"):
    folder = root / entry.key / "google_16k"
    folder.mkdir(parents=True)
    mesh = mesh if mesh is not None else trimesh.creation.box(extents=EXTENTS).apply_translation(OFFSET)
    (folder / "textured.obj").write_text(trimesh.exchange.obj.export_obj(mesh, include_texture=False))
    (folder / "textured.mtl").write_text(f"newmtl material_0\nmap_Kd texture_map.{texture_ext}\n")
    rgb = (np.random.default_rng(0).random((texture_size, texture_size, 3)) * 255).astype(np.uint8)
    Image.fromarray(rgb).save(folder / f"texture_map.{texture_ext}")
    return folder


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HGAC_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_import_gives_exact_mass_properties_png_texture_and_hulls(tmp_path, cache):
    write_object(tmp_path / "src")
    meta = import_object(BOX, tmp_path / "src", FAST)
    folder = cache / "assets" / "ycb" / BOX.key
    a, b, c = EXTENTS
    m = BOX.mass_kg
    assert meta["mass_kg"] == m
    assert np.allclose(meta["com_m"], OFFSET, atol=1e-9)
    expected_inertia = m / 12 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    assert np.allclose(meta["inertia_kgm2"], expected_inertia, rtol=1e-6, atol=1e-12)
    assert meta["volume_m3"] == pytest.approx(a * b * c, rel=1e-9)
    with Image.open(folder / "texture.png") as im:
        assert im.format == "PNG" and im.size == (64, 64)
    with np.load(folder / "collision.npz") as z:
        hull_vertices = np.concatenate([z[k] for k in z.files if k.startswith("vertices_")])
    # the hulls cover the box and stay on it (CoACD may round corners a little)
    assert np.allclose(hull_vertices.min(0), OFFSET - EXTENTS / 2, atol=5e-3)
    assert np.allclose(hull_vertices.max(0), OFFSET + EXTENTS / 2, atol=5e-3)
    assert meta["n_hulls"] >= 1
    with np.load(folder / "surface.npz") as z:
        assert z["faces"].shape == (12, 3)


def test_png_sources_are_accepted_and_reimport_reuses_the_content_cache(tmp_path, cache, monkeypatch):
    import coacd

    write_object(tmp_path / "src", texture_ext="png")
    import_object(BOX, tmp_path / "src", FAST)
    calls = []
    real = coacd.run_coacd
    monkeypatch.setattr(coacd, "run_coacd", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = import_object(BOX, tmp_path / "src", FAST, force=True)
    assert calls == [], "CoACD ran again although its result is cached by content hash"
    assert again["n_hulls"] >= 1
    import_object(BOX, tmp_path / "src", ImportConfig(texture_size=64, coacd_threshold=0.2,
                                                      coacd_mcts_iterations=20, coacd_preprocess_resolution=20))
    assert calls == [1], "a new CoACD parameter must re-derive the hulls"


def test_truncated_obj_is_refused_naming_the_file_and_leaves_no_entry(tmp_path, cache):
    folder = write_object(tmp_path / "src", mesh=trimesh.creation.icosphere(subdivisions=2, radius=0.05))
    obj = folder / "textured.obj"
    text = obj.read_text()
    obj.write_text(text[: int(len(text) * 0.8)])
    with pytest.raises(AssetError, match="textured.obj"):
        import_object(BOX, tmp_path / "src", FAST)
    install_dir = cache / "assets" / "ycb"
    assert not install_dir.exists() or list(install_dir.iterdir()) == []


@pytest.mark.parametrize("content", ["hello, this is not a mesh\n", ""])
def test_non_mesh_file_is_refused_naming_the_file(tmp_path, cache, content):
    folder = write_object(tmp_path / "src")
    (folder / "textured.obj").write_text(content)
    with pytest.raises(AssetError, match=r"textured\.obj"):
        import_object(BOX, tmp_path / "src", FAST)


def test_missing_files_and_broken_texture_are_named(tmp_path, cache):
    with pytest.raises(AssetError, match="900_test_box/google_16k"):
        import_object(BOX, tmp_path / "src", FAST)
    folder = write_object(tmp_path / "src")
    (folder / "texture_map.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    with pytest.raises(AssetError, match="texture_map.jpg"):
        import_object(BOX, tmp_path / "src", FAST)
    (folder / "texture_map.jpg").unlink()
    with pytest.raises(AssetError, match="no texture"):
        import_object(BOX, tmp_path / "src", FAST)
    install_dir = cache / "assets" / "ycb"
    assert not install_dir.exists() or list(install_dir.iterdir()) == []


@pytest.mark.parametrize("workers", [1, 2])  # in this process, and in the spawned worker pool
def test_install_reports_failures_per_object_and_installs_the_rest(tmp_path, cache, workers):
    other = CatalogEntry(id="901", name="broken", mass_kg=0.1, split="known")
    write_object(tmp_path / "src")
    write_object(tmp_path / "src", entry=other)
    (tmp_path / "src" / other.key / "google_16k" / "textured.obj").write_text("v 0 0 0\n")
    results = install_objects([BOX, other], tmp_path / "src", FAST, workers=workers)
    assert list(results) == [BOX.key, other.key]
    assert isinstance(results[BOX.key], dict)
    assert isinstance(results[other.key], AssetError)
    assert (cache / "assets" / "ycb" / BOX.key / "meta.json").is_file()
    assert not (cache / "assets" / "ycb" / other.key).exists()


def test_install_records_a_dead_worker_and_any_other_error_per_object(tmp_path, cache, monkeypatch):
    import sim.assets.install as install

    other = CatalogEntry(id="901", name="other", mass_kg=0.1, split="known")

    def pool_that_dies(fn, jobs, workers, what):
        yield fn(jobs[0])
        raise RuntimeError(f"a {what} worker died (killed)")

    monkeypatch.setattr(install, "import_object", lambda entry, *a: {"key": entry.key})
    monkeypatch.setattr(install, "local_map_unordered", pool_that_dies)
    results = install_objects([BOX, other], tmp_path, FAST, workers=2)
    assert sum(isinstance(r, dict) for r in results.values()) == 1
    failed = [r for r in results.values() if isinstance(r, Exception)]
    assert len(failed) == 1 and isinstance(failed[0], AssetError) and "CoACD import worker died" in str(failed[0])

    def broken(entry, *a):
        raise TypeError("a bug")

    monkeypatch.setattr(install, "import_object", broken)
    results = install_objects([BOX], tmp_path, FAST, workers=1)
    assert isinstance(results[BOX.key], AssetError) and str(results[BOX.key]) == "TypeError: a bug"


def test_download_fails_fast_offline_and_names_install_from(cache, capsys):
    import time

    t0 = time.perf_counter()
    rc = assets_main(["download", "--objects", "025_mug", "--base-url", "http://127.0.0.1:9/", "--timeout", "3"])
    assert rc == 2
    assert time.perf_counter() - t0 < 10
    err = capsys.readouterr().err
    assert "could not download" in err and "install --from" in err


def test_generator_without_meshes_says_how_to_install_them(tmp_path, cache, capsys):
    from sim.generate import main as generate_main

    rc = generate_main(["--out", str(tmp_path / "d"), "--objects", "025_mug", "--samples-per-object", "1"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "025_mug" in err and "python -m sim.assets install --from" in err
    assert not (tmp_path / "d" / "samples").exists()


def test_list_shows_missing_objects(cache, capsys):
    assert assets_main(["list"]) == 0
    out = capsys.readouterr().out
    assert sum(line.endswith("missing") for line in out.splitlines()) == 21 and "025_mug" in out


def test_download_fetches_unpacks_and_installs_from_a_mirror(tmp_path, cache, monkeypatch):
    """The whole download path against an archive served on loopback (the YCB site's layout)."""
    import functools
    import http.server
    import json
    import tarfile
    import threading

    from sim.assets.catalog import _load_cached

    write_object(tmp_path / "src")
    mirror = tmp_path / "mirror"
    (mirror / "google").mkdir(parents=True)
    with tarfile.open(mirror / "google" / f"{BOX.key}_google_16k.tgz", "w:gz") as tar:
        tar.add(tmp_path / "src" / BOX.key, arcname=BOX.key)
    catalog = tmp_path / "catalog.json"
    catalog.write_text(json.dumps({"objects": [{"id": BOX.id, "name": BOX.name, "mass_kg": BOX.mass_kg,
                                                "split": "known"}]}))
    monkeypatch.setenv("HGAC_YCB_CATALOG", str(catalog))
    _load_cached.cache_clear()
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(mirror))
    handler.log_message = lambda *a, **k: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/"
        rc = assets_main(["download", "--base-url", url, "--workers", "1", "--texture-size", "64"])
    finally:
        server.shutdown()
        _load_cached.cache_clear()
    assert rc == 0
    meta = json.loads((cache / "assets" / "ycb" / BOX.key / "meta.json").read_text())
    assert np.allclose(meta["com_m"], OFFSET)
    assert (cache / "downloads" / f"{BOX.key}_google_16k.tgz").is_file()


def test_a_damaged_install_is_caught_naming_the_file_and_repaired_by_install(tmp_path, cache):
    """A truncated or edited file of the asset cache used to change generated samples silently."""
    from sim.assets.importer import verify_installed

    write_object(tmp_path / "src")
    meta = import_object(BOX, tmp_path / "src", FAST)
    folder = cache / "assets" / "ycb" / BOX.key
    assert set(meta["files_sha256"]) == {"visual.obj", "texture.png", "surface.npz", "collision.npz"}
    assert verify_installed(BOX.key) == meta
    for name in meta["files_sha256"]:
        good = (folder / name).read_bytes()
        (folder / name).write_bytes(good[: len(good) // 2])
        with pytest.raises(AssetError, match=rf"{BOX.key}.*damaged.*{name}.*install .*--force"):
            verify_installed(BOX.key)
        (folder / name).write_bytes(good)
    verify_installed(BOX.key)
    (folder / "meta.json").write_text('{"key": "900_test_box", ')
    with pytest.raises(AssetError, match=r"damaged.*meta.json"):
        verify_installed(BOX.key)
    # install (without --force) sees the damage and imports the object again
    (folder / "visual.obj").write_text("v 0 0 0\n")
    repaired = import_object(BOX, tmp_path / "src", FAST)
    assert verify_installed(BOX.key) == repaired and repaired["files_sha256"] == meta["files_sha256"]


@pytest.fixture
def foam_brick_copy(tmp_path, monkeypatch):
    """The installed foam brick copied into a private asset cache (``HGAC_CACHE_DIR``), to damage at will."""
    import json
    import shutil

    from sim.assets.cache import ycb_install_dir

    real = ycb_install_dir() / "061_foam_brick"
    if not (real / "meta.json").is_file():
        pytest.skip("the foam brick is not installed: run `python -m sim.assets install --from DIR`")
    if "files_sha256" not in json.loads((real / "meta.json").read_text()):
        pytest.skip("the installed foam brick predates recorded hashes: run `python -m sim.assets install`")
    monkeypatch.setenv("HGAC_CACHE_DIR", str(tmp_path / "cache"))
    copy = ycb_install_dir() / "061_foam_brick"
    shutil.copytree(real, copy)
    return copy


@pytest.mark.ycb
def test_list_and_load_name_a_damaged_catalog_object(foam_brick_copy, capsys):
    from sim.assets import load_object

    copy = foam_brick_copy
    with open(copy / "visual.obj", "r+b") as fh:
        fh.truncate(1000)
    assert assets_main(["list"]) == 1
    line = next(x for x in capsys.readouterr().out.splitlines() if "061_foam_brick" in x)
    assert "DAMAGED" in line and "visual.obj" in line
    with pytest.raises(AssetError, match=r"061_foam_brick.*damaged.*visual.obj"):
        load_object("061_foam_brick")


@pytest.mark.ycb
def test_verify_command_names_damaged_and_missing_objects_and_the_repair(foam_brick_copy, capsys):
    copy = foam_brick_copy
    assert assets_main(["verify", "--objects", "061_foam_brick"]) == 0
    assert "061_foam_brick             ok" in capsys.readouterr().out
    raw = bytearray((copy / "collision.npz").read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # one flipped byte
    (copy / "collision.npz").write_bytes(bytes(raw))
    assert assets_main(["verify", "--objects", "061_foam_brick", "025_mug"]) == 1
    out, err = capsys.readouterr()
    assert "DAMAGED" in out and "collision.npz" in out and "025_mug                    missing" in out
    assert "0 of 2 objects intact" in out
    assert "install --from DIR --objects 061_foam_brick 025_mug --force" in err
    assert assets_main(["verify", "--objects", "not_an_object"]) == 2


@pytest.mark.ycb
@pytest.mark.parametrize("damaged", ["visual.obj", "surface.npz"])
def test_the_grasp_benchmark_stops_on_a_damaged_asset_before_any_trial(foam_brick_copy, tmp_path, capsys, damaged):
    """It used to record every trial as crashed and exit 0; the damage now ends the run, naming the file."""
    from benchmarks.grasp.__main__ import main

    copy = foam_brick_copy
    with open(copy / damaged, "r+b") as fh:
        fh.truncate(1000)
    out = tmp_path / "run"
    assert main(["--model", "partial", "--protocol", "clean", "--objects", "061_foam_brick", "--trials", "1",
                 "--out", str(out), "--no-rerun", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and damaged in err and "--force" in err
    assert not (out / "trials.jsonl").exists()
