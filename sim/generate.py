"""``python -m sim.generate``: a YCB-Complete-style completion dataset rendered in MuJoCo.

    python -m sim.generate --out DIR [--objects KEY ...] [--samples-per-object N] [--seed S] [--workers W]
        [--backend local|ray] [--address ADDR]
    python -m sim.generate --out DIR --sequences K --frames T ...     # sequences, as YCB-Complete is made
    python -m sim.generate --out DIR --scene packed|pile [--scene-objects N] [--scenes M]   # objects in clutter

Each sample is one settled pose of one YCB object seen by one camera (sometimes behind an
occluder): a 224x224 RGB crop around the object, the partial cloud back-projected from the (optionally noisy)
depth of the object's visible pixels, a ground-truth complete cloud sampled on the mesh at
the same pose, and the camera and object poses. The format is specified in
``docs/dataset.md``.

Sample ``i`` of object ``o`` is drawn from its own seed (``seed``, class index of ``o``, ``i``),
so a run can be split over workers, interrupted and resumed, or extended with more samples,
and gives the same bytes. Every sample is written to a temporary file and renamed into place.

With ``--sequences K --frames T`` each object gets K scenes (settled pose, maybe an occluder), each filmed by a
camera on a smooth hand-held-like path (:mod:`sim.sensors.camera_path`) for T frames; sample ``k * T + t`` is frame
``t`` of sequence ``k``. The ground truth is one point set per object, posed per scene, and the dataset records two
train/test rules: ``frame`` (20% of an object's frames at random) and ``sequence`` (20% of its sequences whole).

With ``--scene packed|pile`` scene ``s`` (a clutter benchmark round's start, :mod:`sim.tasks.clutter`) gives
sample ``s`` of every object it shows, occluded by its neighbours (:class:`ClutterSampleWriter`; docs/dataset.md,
"Clutter datasets").

Backends (:mod:`tooling.pool`): ``local`` (default) runs ``--workers`` spawned processes that write
samples themselves; ``ray`` runs (object, index-range) shards as Ray tasks that return the encoded
samples to this process, which writes them (a Ray worker that dies is rerun; nothing is written
twice or lost, and the cluster needs no shared file system). Both give the same bytes.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sim.assets import asset_fingerprint, load_catalog, require_installed
from sim.geometry.camera import object_crop, transform_points
from sim.physics.clutter import SCENE_KINDS, check_pool
from sim.physics.scene import SimulationError
from sim.sensors.camera_path import CameraPathConfig
from sim.sensors.config import DEPTH_NOISE_MODELS, ObservationConfig, build_world
from sim.sensors.instances import LABEL_INSTANCE0
from sim.sensors.observe import Observation, complete_cloud, object_cloud, observe, resample_to
from sim.sensors.render import one_rasteriser_thread_per_worker
from sim.sensors.views import (
    SAMPLER_VERSION,
    SequenceScene,
    View,
    ViewDistribution,
    sample_sequence_scene,
    sample_view,
    ycb_occluder_pool,
)
from sim.tasks.clutter import ClutterConfig, ClutterTask
from tooling.cli import CLI_ERRORS, interrupt_exit_code, option, parsed_fields, raise_on_sigterm, report_error
from tooling.cli import build_parser as build_config_parser
from tooling.files import atomic_write, config_to_dict, write_error
from tooling.pool import (
    BACKEND_FLAGS,
    BackendConfig,
    local_map_unordered,
    preflight,
    ray_map_shards,
    shards_of,
)
from tooling.provenance import environment, warn_if_different
from tooling.runfolder import RunFolder

DEFAULT_SCENES = 200
"""Clutter scenes of a clutter dataset unless ``--scenes`` says otherwise."""
CLUTTER_MIN_POINTS = 256
"""An object of a clutter scene gives a sample when it shows at least this many valid depth pixels (the single
samples' rule: views with fewer are redrawn there)."""
POOL_RUN = 8
"""Samples per task of the local process pool (one object's, in index order): long enough for the
observe/finish overlap of :meth:`SampleWriter.encode_many`, short enough to spread the work."""

TEST_EVERY = 5
"""Sample ``i`` is in the test split when ``i % TEST_EVERY == TEST_EVERY - 1``: 80/20 per object."""


def split_of(sample_index: int) -> str:
    return "test" if sample_index % TEST_EVERY == TEST_EVERY - 1 else "train"


SPLIT_RULES = ("frame", "sequence")
"""The train/test rules a sequence dataset records; the first is its default (``split`` of each sample)."""
SEQUENCE_TEST_FRACTION = 0.2
MAX_SEQUENCES = 1000
MAX_FRAMES = 10_000
MAX_FRAMES_PER_OBJECT = 100_000
"""Sample files are named by a five-digit index (``00000.npz``): ``sequences x frames`` stays below 10^5."""
SEQUENCE_SCHEMA_VERSION = 2
"""The ``schema_version`` of a sequence dataset's header (single-sample datasets keep version 1, and their bytes)."""
# the seeds' stream tags (last, non-zero: numpy equates a seed list with the list padded by zeros)
_SCENE_STREAM, _FRAME_STREAM, _CLOUD_STREAM, _SPLIT_STREAM = 2_000_003, 2_000_029, 3_000_017, 4_000_037


def _share(n: int) -> int:
    """``SEQUENCE_TEST_FRACTION`` of ``n``, rounded half up."""
    return int(np.floor(SEQUENCE_TEST_FRACTION * n + 0.5))


def sequence_test_sets(seed: int, class_index: int, sequences: int, frames: int) -> tuple[list[int], list[int]]:
    """``(test sample indices of the frame rule, test sequence indices of the sequence rule)`` of one object:
    20% of its ``sequences * frames`` samples (rounded half up) drawn at random, and 20% of its sequences
    (rounded half up, at least one), from ``seed`` and the object's class index alone."""
    rng = np.random.default_rng([seed, class_index, _SPLIT_STREAM])
    n = sequences * frames
    test_frames = sorted(int(i) for i in rng.permutation(n)[:_share(n)])
    test_sequences = sorted(int(k) for k in rng.permutation(sequences)[:max(1, _share(sequences))])
    return test_frames, test_sequences


@dataclass(frozen=True, kw_only=True)
class GenerateConfig(ObservationConfig):
    """What a dataset is made of: how each sample is seen (:class:`ObservationConfig`; by default noisy depth and
    YCB or primitive occluders half of the time) and how many samples of which objects. Every field but ``out``,
    ``objects``, ``samples_per_object``, ``workers`` and ``backend`` defines the samples: resuming into a folder
    made with other values is refused."""

    out: Path = field(metadata={"help": "dataset folder (created; resumed or extended if it exists)"})
    objects: tuple[str, ...] = option((), "catalog keys (default: the 21 YCB-Video objects)")
    samples_per_object: int | None = option(None, "samples of each object (default 200); a larger number extends a "
                                                  "dataset. With --sequences: sequences x frames")
    sequences: int | None = option(None, f"make sequences: this many scenes per object (2..{MAX_SEQUENCES}), each "
                                         "filmed by a moving camera for --frames frames")
    frames: int | None = option(None, f"frames of each sequence (2..{MAX_FRAMES}; sequences x frames <= "
                                      f"{MAX_FRAMES_PER_OBJECT})")
    seed: int = option(0, "seed of every draw: the same seed gives the same samples")
    workers: int = option(1, "parallel processes (one scene each); with --backend ray and no --address, the CPUs "
                          "of the local Ray instance")
    depth_noise: str = option("realsense", "depth noise model (sim.sensors.noise)", choices=DEPTH_NOISE_MODELS)
    occluder_probability: float = option(0.5, "chance that a sample has an occluder in front of the object")
    n_ycb_occluders: int = option(2, "other YCB objects available as occluders in each object's scene")
    save_depth: bool = option(False, "also store depth (uint16 mm) and segmentation (uint8) images")
    view: ViewDistribution = field(default_factory=lambda: ViewDistribution(search_downscale=4))
    """Ranges of poses, cameras and occluders (its ``occluder_probability`` is replaced by this config's);
    occluder placements are searched at 1/4 resolution first (``search_downscale``; 1 draws exactly the views of
    datasets made before it existed)."""
    backend: BackendConfig = field(default_factory=BackendConfig)
    """Where samples are made (local processes or Ray); never changes a sample."""
    camera_path: CameraPathConfig = field(default_factory=CameraPathConfig)
    """With ``sequences``: how the camera moves between frames (:mod:`sim.sensors.camera_path`)."""
    scene: str = option("single", "single: one object per sample (above); packed / pile: clutter scenes of "
                        "--scene-objects objects (sim.physics.clutter), one sample per object seen, occluded by its "
                        "neighbours (docs/dataset.md, 'Clutter datasets')", choices=("single", *SCENE_KINDS))
    scene_objects: int = option(5, "objects per clutter scene, drawn per scene from --objects (default the 21)")
    clutter_view: str = option("side", "clutter view: side (GIGA's one side view) or vgn (VGN's six views, each "
                               "object's cloud the union of its points in them)", choices=("side", "vgn"))
    scenes: int | None = option(None, f"clutter scenes to make (default {DEFAULT_SCENES}; a larger number extends "
                                      "the dataset): scene s gives sample s of every object it shows")

    RUN_FIELDS = ("out", "objects", "samples_per_object", "workers", "backend", "scenes")
    SEQUENCE_FIELDS = ("sequences", "frames", "camera_path")
    """Recorded only in a sequence dataset's header: a single-sample one keeps the bytes it had before they existed."""
    CLUTTER_FIELDS = ("scene", "scene_objects", "clutter_view")
    """Recorded only in a clutter dataset's header (the same reason)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))  # a str is welcome too
        object.__setattr__(self, "objects", (self.objects,) if isinstance(self.objects, str) else tuple(self.objects))
        super().__post_init__()
        self._check_clutter()
        self._check_sequences()
        checks = [
            (self.seed >= 0, f"seed must be >= 0, got {self.seed}"),
            (self.samples_per_object >= 1, f"samples_per_object must be >= 1, got {self.samples_per_object}"),
            (0 <= self.occluder_probability <= 1,
             f"occluder_probability must be in [0, 1], got {self.occluder_probability}"),
            (self.workers >= 1, f"workers must be >= 1, got {self.workers}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def _check_clutter(self) -> None:
        """With ``scene`` packed or pile: scenes instead of samples per object, no sequences, local processes."""
        if self.scene == "single":
            if self.scenes is not None:
                raise ValueError("--scenes is for clutter datasets: add --scene packed or --scene pile")
            return
        if self.scene not in SCENE_KINDS:
            raise ValueError(f"scene must be single, {' or '.join(SCENE_KINDS)}, got {self.scene!r}")
        given = [f for f, v in (("--samples-per-object", self.samples_per_object), ("--sequences", self.sequences),
                                ("--frames", self.frames)) if v is not None]
        if given:
            raise ValueError(f"{', '.join(given)}: not with --scene {self.scene} (a clutter dataset has --scenes M; "
                             "scene s gives sample s of every object it shows)")
        if self.backend.name != "local":
            raise ValueError(f"--backend {self.backend.name}: clutter datasets run in local processes (--workers)")
        if self.scene_objects < 1:
            raise ValueError(f"scene_objects must be >= 1, got {self.scene_objects}")
        if self.scenes is None:
            object.__setattr__(self, "scenes", DEFAULT_SCENES)
        if not 1 <= self.scenes <= MAX_FRAMES_PER_OBJECT:
            raise ValueError(f"scenes must be in 1..{MAX_FRAMES_PER_OBJECT} (samples are named by a five-digit "
                             f"index), got {self.scenes}")
        object.__setattr__(self, "samples_per_object", self.scenes)

    def _check_sequences(self) -> None:
        """``sequences`` and ``frames`` together and in range; ``samples_per_object`` then follows from them."""
        k, t = self.sequences, self.frames
        if k is None and t is None:
            if self.samples_per_object is None:
                object.__setattr__(self, "samples_per_object", 200)
            return
        if k is None or t is None:
            raise ValueError("sequences and frames go together: give both (--sequences K --frames T), or neither")
        if not 2 <= k <= MAX_SEQUENCES:
            raise ValueError(f"sequences must be in 2..{MAX_SEQUENCES} (the sequence split holds whole sequences "
                             f"out, so it needs two), got {k}")
        if not 2 <= t <= MAX_FRAMES:
            raise ValueError(f"frames must be in 2..{MAX_FRAMES}, got {t}")
        if k * t > MAX_FRAMES_PER_OBJECT:
            raise ValueError(f"sequences x frames must be <= {MAX_FRAMES_PER_OBJECT} per object (samples are named "
                             f"by a five-digit index), got {k} x {t} = {k * t}")
        if self.samples_per_object not in (None, k * t):
            raise ValueError(f"samples_per_object is sequences x frames ({k * t}) with sequences; got "
                             f"{self.samples_per_object}: leave it out")
        object.__setattr__(self, "samples_per_object", k * t)

    def identity(self) -> dict:
        """The settings that determine the samples' content (JSON-ready), and the view sampler's version."""
        skip = (self.RUN_FIELDS + (self.SEQUENCE_FIELDS if self.sequences is None else ())
                + (self.CLUTTER_FIELDS if self.scene == "single" else ()))
        out = {**config_to_dict(self, skip), "sampler_version": SAMPLER_VERSION}
        if self.scene != "single":  # the pool the scenes draw from decides their content
            out["clutter_pool"] = list(self.objects or load_catalog().shipped_keys)
            out["clutter_min_points"] = CLUTTER_MIN_POINTS
        return out


@dataclass
class SampleTask:
    key: str
    class_index: int
    index: int
    occluders: tuple[str, ...] = field(default=())
    sequence: int | None = None
    """With sequences: the sequence (scene) and frame of this sample (``index = sequence * frames + frame``)."""
    frame: int | None = None
    splits: tuple[str, ...] = ()
    """With sequences: ``train``/``test`` under each of :data:`SPLIT_RULES`, in that order."""


def occluder_pool(config: GenerateConfig, class_index: int, key: str, pool: Sequence[str]) -> tuple[str, ...]:
    """YCB occluders of one object's scene, drawn from the seed (not from which objects are generated)."""
    return ycb_occluder_pool(config.seed, class_index, key, pool, config.n_ycb_occluders)


def sample_path(out: Path, key: str, index: int) -> Path:
    return out / "samples" / key / f"{index:05d}.npz"


class SampleWriter:
    """Builds scenes lazily (one per object) and writes samples. One per worker process."""

    def __init__(self, config: GenerateConfig):
        self.config = config
        self._scene = None
        self._renderer = None
        self._key = None
        self._sequence: tuple[int, SequenceScene] | None = None
        """With sequences: the sequence the scene now holds, and its camera path."""
        self._object_cloud: np.ndarray | None = None
        """With sequences: the object's ground-truth points in its own frame (drawn once per object)."""

    def scene_for(self, task: SampleTask):
        """The scene and renderer of ``task``'s object (built on first use, reused after)."""
        if self._key != task.key:
            self.close()
            self._scene, self._renderer = build_world(self.config, task.key, task.occluders)
            self._key = task.key
        return self._scene, self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._scene = self._renderer = self._key = self._sequence = self._object_cloud = None

    def make_sample(self, task: SampleTask) -> dict[str, np.ndarray]:
        """The arrays of one sample (see docs/dataset.md)."""
        return self.finish(self.observe(task))

    def observe(self, task: SampleTask) -> _Observed:
        """The part of a sample that needs the scene: drop, settle, view search, observation."""
        if task.sequence is not None:
            return self._observe_frame(task)
        c = self.config
        scene, renderer = self.scene_for(task)
        rng = np.random.default_rng([c.seed, task.class_index, task.index])
        try:
            view = sample_view(scene, renderer, replace(c.view, occluder_probability=c.occluder_probability),
                               rng, noise=c.depth_noise_model)
        except SimulationError as exc:
            raise SimulationError(f"sample {task.index} of {task.key}: {exc}") from exc
        pos, quat = scene.target_pose()
        return _Observed(task, scene, view, rng, scene.target_transform(), pos, quat)

    def _observe_frame(self, task: SampleTask) -> _Observed:
        """Frame ``task.frame`` of sequence ``task.sequence``: the sequence's scene (drawn from its own seed when the
        scene holds another one, so a frame's bytes do not depend on which frames were made before it), the
        camera moved to the frame's place on the path, one observation with the frame's own depth noise."""
        c = self.config
        scene, renderer = self.scene_for(task)
        if self._object_cloud is None:
            self._object_cloud = object_cloud(scene.target_asset, c.n_points,
                                              np.random.default_rng([c.seed, task.class_index, _CLOUD_STREAM]))
        if self._sequence is None or self._sequence[0] != task.sequence:
            self._sequence = None  # a failure below leaves no half-made scene to be taken for this one
            rng = np.random.default_rng([c.seed, task.class_index, task.sequence, _SCENE_STREAM])
            dist = replace(c.view, occluder_probability=c.occluder_probability)
            try:
                made = sample_sequence_scene(scene, renderer, dist, c.camera_path, c.frames, rng)
            except SimulationError as exc:
                raise SimulationError(f"sequence {task.sequence} of {task.key}: {exc}") from exc
            self._sequence = (task.sequence, made)
        made = self._sequence[1]
        camera = made.camera(task.frame)
        scene.set_camera(camera)
        rng = np.random.default_rng([c.seed, task.class_index, task.sequence, task.frame, _FRAME_STREAM])
        obs: Observation = observe(scene, renderer, noise=c.depth_noise_model, rng=rng)
        if len(obs.partial_world) == 0:
            raise SimulationError(f"frame {task.frame} of sequence {task.sequence} of {task.key}: no depth reading "
                                  "on the object")
        view = View(obs, camera, made.occluder, made.occluder_key, made.settle_seconds)
        pos, quat = scene.target_pose()
        return _Observed(task, scene, view, rng, scene.target_transform(), pos, quat, self._object_cloud)

    def finish(self, observed: _Observed) -> dict[str, np.ndarray]:
        """The rest of a sample, from what :meth:`observe` kept: it reads no scene state (only the target's
        mesh), so it may run while the scene already sets up the next sample."""
        c = self.config
        task, view, rng, pos, quat = observed.task, observed.view, observed.rng, observed.pos, observed.quat
        obs = view.observation
        rgb, K_rgb, crop_box = object_crop(obs.rgb, obs.target_mask, obs.K_rgb, out_size=c.rgb_size)
        partial = resample_to(obs.partial_world, c.n_points, rng).astype(np.float32)
        if task.sequence is None:
            complete = complete_cloud(observed.scene, c.n_points, rng, T_world_object=observed.T_world_object)
        else:  # the object's one point set, at this scene's pose
            complete = transform_points(observed.T_world_object, observed.object_points).astype(np.float32)

        sample = {
            "rgb": rgb,
            "partial": partial,
            "complete": complete,
            "partial_unique": np.int32(min(len(obs.partial_world), c.n_points)),
            "n_visible_points": np.int32(len(obs.partial_world)),
            "occlusion_ratio": np.float32(obs.occlusion_ratio),
            **view_fields(c, obs, view.camera, K_rgb, crop_box, pos, quat),
            "occluder": np.str_(view.occluder_key or ""),
            "object_key": np.str_(task.key),
            "class_index": np.int32(task.class_index),
            "sample_index": np.int32(task.index),
            "split": np.str_(split_of(task.index)),
            "object_split": np.str_(load_catalog().get(task.key).split),
        }
        if task.sequence is not None:
            sample["split"] = np.str_(task.splits[0])  # the default rule's
            sample["camera_roll_deg"] = np.float64(view.camera.roll_deg)
            sample["sequence_index"] = np.int32(task.sequence)
            sample["frame_index"] = np.int32(task.frame)
            for rule, split in zip(SPLIT_RULES, task.splits, strict=True):
                sample[f"split_{rule}"] = np.str_(split)
        if c.save_depth:
            sample.update(depth_fields(obs))
        return sample

    def encode(self, task: SampleTask) -> bytes:
        """The ``.npz`` file of one sample, as bytes (what both backends write)."""
        return _npz_bytes(self.make_sample(task))

    def _finish_encoded(self, observed: _Observed) -> bytes:
        return _npz_bytes(self.finish(observed))

    def encode_many(self, tasks: Iterable[SampleTask]) -> Iterator[tuple[SampleTask, bytes]]:
        """``(task, encode(task))`` in order, with each sample's second half (resampling, ground truth,
        compression: :meth:`finish`) run on a helper thread while this one observes the next sample.

        The bytes are those of :meth:`encode`: each sample has its own generator, used in the same order,
        and the second half reads no scene state. Settling and rendering release the GIL, which is what the
        overlap runs in. A failing sample raises after the samples before it have been yielded.
        """
        with ThreadPoolExecutor(1, thread_name_prefix="sample-finish") as pool:
            pending = None
            for task in tasks:
                try:
                    observed = self.observe(task)
                except BaseException:
                    if pending is not None:
                        yield pending[0], pending[1].result()
                    raise
                queued = (task, pool.submit(self._finish_encoded, observed))  # runs while the last is written
                if pending is not None:
                    yield pending[0], pending[1].result()
                pending = queued
            if pending is not None:
                yield pending[0], pending[1].result()

    def write(self, task: SampleTask) -> Path:
        path = sample_path(self.config.out, task.key, task.index)
        if not path.is_file():
            write_sample(path, self.encode(task))
        return path

    def write_many(self, tasks: Sequence[SampleTask]) -> Iterator[Path]:
        """Write the missing samples of ``tasks`` (pipelined as :meth:`encode_many`), yielding each path once
        its file is complete."""
        todo = [t for t in tasks if not sample_path(self.config.out, t.key, t.index).is_file()]
        for task, data in self.encode_many(todo):
            path = sample_path(self.config.out, task.key, task.index)
            write_sample(path, data)
            yield path


@dataclass
class _Observed:
    """What :meth:`SampleWriter.observe` hands to :meth:`SampleWriter.finish`."""

    task: SampleTask
    scene: object
    """The object's scene (only its target mesh is read later)."""
    view: object
    """The :class:`sim.sensors.views.View` (its observation's images and cloud are owned copies)."""
    rng: np.random.Generator
    """The sample's generator, where the view sampling left it."""
    T_world_object: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    object_points: np.ndarray | None = None
    """With sequences: the object's ground-truth points in its own frame (kept here: the writer drops its copy when
    it moves on to the next object while this sample is finished)."""


def view_fields(config: GenerateConfig, obs: Observation, camera, K_rgb: np.ndarray, crop_box: np.ndarray,
                pos: np.ndarray, quat: np.ndarray) -> dict[str, np.ndarray]:
    """The fields of a sample that say how it was seen (docs/dataset.md): the crop's and the camera's intrinsics,
    the camera and object poses (world frame, metres; quaternion wxyz) and the camera's placement; the same for a
    single-object sample and a clutter scene's, in the files' order."""
    return {
        "K_rgb": K_rgb,
        "crop_box": crop_box,
        "K_camera": obs.K_depth,
        "camera_size": np.array([config.camera_height, config.camera_width], dtype=np.int32),
        "T_world_camera": obs.T_world_camera,
        "T_world_object": obs.T_world_object,
        "object_pos": pos,
        "object_quat_wxyz": quat,
        "camera_distance": np.float64(camera.distance),
        "camera_azimuth_deg": np.float64(camera.azimuth_deg),
        "camera_elevation_deg": np.float64(camera.elevation_deg),
        "camera_look_at": np.asarray(camera.target, dtype=np.float64),
    }


def depth_fields(obs: Observation) -> dict[str, np.ndarray]:
    """``--save-depth``'s fields: the depth frame in millimetres (uint16, 0 = no return) and the segmentation."""
    return {"depth_mm": np.clip(np.round(obs.depth * 1000), 0, 65535).astype(np.uint16),
            "segmentation": obs.segmentation.astype(np.uint8)}


def _npz_bytes(sample: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **sample)
    return buffer.getvalue()


def write_sample(path: Path, data: bytes) -> None:
    try:
        with atomic_write(path) as fh:  # a file under its final name is always complete
            fh.write(data)
    except OSError as exc:  # a full disk: nothing half-written stays (the temporary file is removed)
        raise write_error(path, exc, "the samples written before are kept; free some space and run the same "
                          "command again to resume") from exc


_WORKER: SampleWriter | None = None


def _worker_init(config: GenerateConfig) -> None:
    """Pool initializer; the pool's workers die with the driver, so no sample is written after it (and its
    folder lock) is gone."""
    global _WORKER
    one_rasteriser_thread_per_worker()
    _WORKER = SampleWriter(config)


def _worker_write(tasks: list[SampleTask]) -> int:
    """Pool task: write a run of one object's samples (pipelined); returns how many were written."""
    assert _WORKER is not None
    return sum(1 for _ in _WORKER.write_many(tasks))


def _encode_shard(config: GenerateConfig, tasks: list[SampleTask]) -> list[tuple[str, int, bytes]]:
    """Ray task: the encoded samples of one shard (one object). The writer (and its compiled scene) is
    kept between tasks that the same worker process runs for the same config."""
    global _WORKER
    if _WORKER is None or _WORKER.config != config:
        if _WORKER is not None:
            _WORKER.close()
        one_rasteriser_thread_per_worker()
        _WORKER = SampleWriter(config)
    return [(t.key, t.index, data) for t, data in _WORKER.encode_many(tasks)]


def _dataset_header(config: GenerateConfig, tasks: Sequence[SampleTask]) -> dict:
    from hgac.data.ycb_complete import SCHEMA_VERSION  # here, not at the top: workers need no torch

    catalog = load_catalog()
    objects = []
    for key in dict.fromkeys(t.key for t in tasks):
        e = catalog.get(key)
        pool = next(t.occluders for t in tasks if t.key == key)
        objects.append({"key": key, "class_index": catalog.index(key), "split": e.split, "mass_kg": e.mass_kg,
                        "occluders": list(pool),
                        "assets_sha256": {k: asset_fingerprint(k) for k in (key, *pool)}})
        if config.sequences is not None:
            objects[-1]["test_frames"], objects[-1]["test_sequences"] = sequence_test_sets(
                config.seed, objects[-1]["class_index"], config.sequences, config.frames)
    objects.sort(key=lambda o: o["class_index"])  # catalog order: the same objects however they were listed
    header = {"schema_version": SCHEMA_VERSION, "format": "hgac-ycb-complete-sim", "generator": config.identity(),
              "catalog": catalog_prefix(catalog, [o["class_index"] for o in objects]), "test_every": TEST_EVERY,
              "objects": objects,
              "created_with": environment()}
    if config.sequences is not None:  # the split rules replace test_every (docs/dataset.md)
        del header["test_every"]
        header["schema_version"] = SEQUENCE_SCHEMA_VERSION
        header["sequences"] = {"per_object": config.sequences, "frames": config.frames,
                               "split_rules": list(SPLIT_RULES), "test_fraction": SEQUENCE_TEST_FRACTION}
    return header


def catalog_prefix(catalog, class_indices: Sequence[int]) -> list[str]:
    """The catalog keys a dataset's class indices refer to: the shipped objects, then the user's objects up to the
    last one the dataset holds (a dataset of the shipped objects records the same list however many objects the
    user has added since)."""
    n = max([len(catalog.shipped_keys), *(i + 1 for i in class_indices)])
    return list(catalog.keys[:n])


def _differing_settings(there: dict, now: dict, prefix: str = "") -> list[tuple[str, str, str]]:
    """``(dotted.key, value there, value now)`` for every leaf setting that differs; ``<absent>`` for a missing one."""
    out = []
    for key in sorted(set(there) | set(now)):
        a, b = there.get(key, _ABSENT), now.get(key, _ABSENT)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differing_settings(a, b, f"{prefix}{key}.")
        else:
            out.append((prefix + key, "<absent>" if a is _ABSENT else repr(a), "<absent>" if b is _ABSENT else repr(b)))
    return out


_ABSENT = object()


HEADER = "dataset.json"


def settle_header(folder: RunFolder, config: GenerateConfig, tasks: Sequence[SampleTask]) -> dict | None:
    """Write ``dataset.json``, or check that an existing one was made with the same settings and assets and merge
    this run's objects into it (:func:`merge_header`, the hook of the :class:`~tooling.runfolder.RunFolder`)."""
    return folder.settle_identity(HEADER, lambda: _dataset_header(config, tasks), what=f"dataset {config.out}",
                         fix="it describes the samples of this folder: restore it, or use another --out",
                         merge=lambda old, new: merge_header(config.out, old, new))


def merge_header(out: Path, old: dict, new: dict) -> dict | None:
    """The header of dataset folder ``out`` once this run's (``new``) is merged into the one there (``old``): None
    when nothing changes (its bytes stay), else the header to write (the objects of both, the longer catalog, the
    creator's environment). A ``ValueError`` refuses a header of other settings, catalog or assets."""
    new = dict(new)  # the caller's header stays as it was made
    lacking = [k for k in ("schema_version", "generator", "objects") if k not in old]
    if lacking or not isinstance(old.get("objects"), list):
        raise ValueError(f"{out / HEADER} is not a dataset header (it lacks "
                         f"{', '.join(lacking) or 'a list of objects'}): it describes the samples of this folder: "
                         "restore it, or use another --out")
    there, now = old.get("catalog") or [], new["catalog"]
    common = min(len(there), len(now))
    if there[:common] != now[:common]:
        raise ValueError(
            f"{out} holds a dataset whose class indices refer to another catalog:\n"
            f"  there: {', '.join(there)}\n  now:   {', '.join(now)}\n"
            "(an object was removed from or re-added to the user catalog). Restore the catalog, or use another "
            "--out.")
    new["catalog"] = there if len(there) >= len(now) else now
    for field_name in ("schema_version", "generator"):
        there, now = old.get(field_name), new[field_name]
        if there != now:
            if isinstance(there, dict) and isinstance(now, dict):  # name the settings, not the whole dicts
                differ = _differing_settings(there, now)
                there = ", ".join(f"{k}={a}" for k, a, _ in differ)
                now = ", ".join(f"{k}={b}" for k, _, b in differ)
            raise ValueError(
                f"{out} holds a dataset made with other settings ({field_name} differs):\n"
                f"  there: {there}\n  now:   {now}\n"
                "Use the same settings to resume or extend it, or another --out."
            )
    by_key = {o["key"]: o for o in old["objects"]}
    for o in new["objects"]:
        if o["key"] in by_key and by_key[o["key"]]["assets_sha256"] != o["assets_sha256"]:
            raise ValueError(f"the installed assets of {o['key']} (or its occluders) differ from those "
                             f"{out} was generated with; use another --out")
        by_key[o["key"]] = o
    new["objects"] = sorted(by_key.values(), key=lambda o: o["class_index"])
    # samples were drawn with the creator's libraries: say so when this run's differ (docs/portability.md)
    warn_if_different(f"dataset {out}", old.get("created_with"))
    new["created_with"] = old.get("created_with", new["created_with"])
    if new == {**old, "objects": sorted(old["objects"], key=lambda o: o["class_index"])}:
        # Nothing changed (older code listed objects in command-line order: that counts as no change): a
        # resumed or repeated run leaves the header's bytes, and every fingerprint of them, alone.
        return None
    return new


def remove_stale_temporaries(out: Path) -> int:
    """Delete temporary files a killed run left behind; returns how many."""
    n = 0
    for tmp in [*(out / "samples").glob("*/.*.tmp"), *(out / "scenes").glob(".*.tmp")]:
        tmp.unlink(missing_ok=True)
        n += 1
    return n


def plan_tasks(config: GenerateConfig) -> list[SampleTask]:
    catalog = load_catalog()
    tasks = []
    for e in catalog.resolve(list(config.objects)):
        ci = catalog.index(e.key)
        pool = occluder_pool(config, ci, e.key, catalog.shipped_keys)
        if config.sequences is None:
            tasks.extend(SampleTask(e.key, ci, i, pool) for i in range(config.samples_per_object))
            continue
        test_frames, test_sequences = map(set, sequence_test_sets(config.seed, ci, config.sequences, config.frames))
        for k in range(config.sequences):
            for t in range(config.frames):
                i = k * config.frames + t
                splits = ("test" if i in test_frames else "train", "test" if k in test_sequences else "train")
                tasks.append(SampleTask(e.key, ci, i, pool, sequence=k, frame=t, splits=splits))
    return tasks


# ---------------------------------------------------------------------------------------------- clutter datasets
def scene_marker(out: Path, scene: int) -> Path:
    """The file that says clutter scene ``scene``'s samples are all written (the keys it gave, JSON)."""
    return out / "scenes" / f"{scene:05d}.json"


class ClutterSampleWriter:
    """Writes the samples of clutter scenes (``--scene packed|pile``): scene ``s`` is round ``s`` of
    :class:`sim.tasks.clutter.ClutterTask` (seeded by the dataset's seed, the scene index and kind), observed once
    from its side view; every object with at least :data:`CLUTTER_MIN_POINTS` valid depth pixels gives sample ``s``
    of that object. One per worker process."""

    def __init__(self, config: GenerateConfig):
        c = self.config = config
        self.task = ClutterTask(ClutterConfig(
            scene=c.scene, n_objects=c.scene_objects, pool=tuple(c.objects), seed=c.seed, n_points=c.n_points,
            rgb_size=c.rgb_size, camera_height=c.camera_height, camera_width=c.camera_width,
            camera_fovy_deg=c.camera_fovy_deg, depth_noise=c.depth_noise, noise=c.noise,
            min_points=CLUTTER_MIN_POINTS, physics=c.physics, view=c.clutter_view))

    def close(self) -> None:
        self.task.close()

    def samples(self, scene_index: int) -> list[dict[str, np.ndarray]]:
        """The samples of scene ``scene_index`` (docs/dataset.md), one per object seen, in body order."""
        c, task = self.config, self.task
        start = task.initialize_episode(scene_index)
        setups = task.get_observation(0, scene_index)
        scene = task.scene
        state = scene.get_state()
        catalog = load_catalog()
        poses = np.full((len(start.objects), 7), np.nan)
        poses[list(start.present)] = scene.object_poses()[list(start.present)]
        out = []
        for i, setup in setups:
            obs = setup.view.observation
            camera = setup.view.camera  # the view the sample's image and camera are those of
            for j in scene.present():  # the object alone: its silhouette unoccluded, to say how much is hidden
                if j != i:
                    scene.remove_object(j)
            scene.forward()
            scene.set_camera(camera)
            _, alone = task.renderer.depth_and_segmentation()
            scene.set_state(state)
            scene.forward()
            whole = int((alone == LABEL_INSTANCE0 + i).sum())
            seen = int(obs.visible_pixels)
            rgb, K_rgb, crop_box = object_crop(obs.rgb, obs.target_mask, obs.K_rgb, out_size=c.rgb_size)
            pos, quat = poses[i, :3].copy(), poses[i, 3:].copy()
            sample = {
                "rgb": rgb,
                "partial": setup.partial,
                "complete": setup.complete,
                "partial_unique": np.int32(setup.partial_unique),
                "n_visible_points": np.int32(len(obs.partial_world)),
                "occlusion_ratio": np.float32(max(0.0, 1.0 - seen / whole) if whole else 0.0),
                **view_fields(c, obs, camera, K_rgb, crop_box, pos, quat),
                "occluder": np.str_(""),
                "object_key": np.str_(setup.key),
                "class_index": np.int32(catalog.index(setup.key)),
                "sample_index": np.int32(scene_index),
                "split": np.str_(split_of(scene_index)),
                "object_split": np.str_(catalog.get(setup.key).split),
                "scene": np.str_(c.scene),
                "scene_index": np.int32(scene_index),
                "scene_object": np.int32(i),
                "scene_object_keys": np.array(start.objects, dtype=np.str_),
                "scene_object_poses": poses,
            }
            if c.save_depth:
                sample.update(depth_fields(obs))
            out.append(sample)
        return out

    def write_scene(self, scene_index: int) -> int:
        """Write scene ``scene_index``'s samples (each atomically), then its marker; how many samples."""
        out = self.config.out
        samples = self.samples(scene_index)
        for sample in samples:
            write_sample(sample_path(out, str(sample["object_key"]), scene_index), _npz_bytes(sample))
        marker = scene_marker(out, scene_index)
        marker.parent.mkdir(parents=True, exist_ok=True)
        try:
            with atomic_write(marker, "w") as fh:
                fh.write(json.dumps([str(x["object_key"]) for x in samples]) + "\n")
        except OSError as exc:
            raise write_error(marker, exc, "the scenes written before are kept; free some space and run the same "
                              "command again to resume") from exc
        return len(samples)


_CLUTTER_WORKER: ClutterSampleWriter | None = None


def _clutter_worker_init(config: GenerateConfig) -> None:
    global _CLUTTER_WORKER
    one_rasteriser_thread_per_worker()
    _CLUTTER_WORKER = ClutterSampleWriter(config)


def _clutter_worker_write(scene_index: int) -> int:
    assert _CLUTTER_WORKER is not None
    return _CLUTTER_WORKER.write_scene(scene_index)


def _clutter_header(config: GenerateConfig) -> dict:
    from hgac.data.ycb_complete import SCHEMA_VERSION  # here, not at the top: workers need no torch

    catalog = load_catalog()
    pool = list(config.objects or catalog.shipped_keys)
    objects = sorted(({"key": k, "class_index": catalog.index(k), "split": catalog.get(k).split,
                       "mass_kg": catalog.get(k).mass_kg, "occluders": [],
                       "assets_sha256": {k: asset_fingerprint(k)}} for k in pool), key=lambda o: o["class_index"])
    return {"schema_version": SCHEMA_VERSION, "format": "hgac-ycb-complete-sim", "generator": config.identity(),
            "catalog": catalog_prefix(catalog, [o["class_index"] for o in objects]), "test_every": TEST_EVERY,
            "objects": objects, "created_with": environment()}


def generate_clutter(config: GenerateConfig, progress: bool = True) -> list[Path]:
    """Write every clutter scene of ``config`` not yet marked done (``scenes/<s>.json``); the paths of all the
    samples. Refuses a pool that cannot make the scenes before writing anything."""
    pool = tuple(config.objects or load_catalog().shipped_keys)
    require_installed(sorted(pool))
    check_pool(pool, config.scene_objects)
    with RunFolder(config.out, busy=f"another sim.generate run is writing to {config.out}") as folder:
        folder.settle_identity(HEADER, lambda: _clutter_header(config), what=f"dataset {config.out}",
                      fix="it describes the samples of this folder: restore it, or use another --out",
                      merge=lambda old, new: merge_header(config.out, old, new))
        remove_stale_temporaries(config.out)
        todo = [s for s in range(config.scenes) if not scene_marker(config.out, s).is_file()]
        bar = tqdm(total=config.scenes, initial=config.scenes - len(todo), desc="generating clutter scenes",
                   unit="scene", disable=not progress)
        try:
            if config.workers <= 1 or len(todo) <= 1:
                writer = ClutterSampleWriter(config)
                try:
                    for s in todo:
                        writer.write_scene(s)
                        bar.update()
                finally:
                    writer.close()
            else:
                for _ in local_map_unordered(_clutter_worker_write, todo, config.workers, _clutter_worker_init,
                                             (config,), what="sim.generate"):
                    bar.update()
        finally:
            bar.close()
        paths = []
        for s in range(config.scenes):
            keys = json.loads(scene_marker(config.out, s).read_text())
            paths += [sample_path(config.out, k, s) for k in keys]
        return paths


def generate(config: GenerateConfig, progress: bool = True) -> list[Path]:
    """Write every missing sample of ``config``; returns the paths of all its samples.

    Holds an exclusive lock on ``out/.lock`` while it runs: two runs cannot share a folder.
    """
    if config.scene != "single":
        return generate_clutter(config, progress)
    tasks = plan_tasks(config)
    require_installed(sorted({t.key for t in tasks} | {k for t in tasks for k in t.occluders}))
    with RunFolder(config.out, busy=f"another sim.generate run is writing to {config.out}") as folder:
        return _generate_locked(folder, config, tasks, progress)


def _generate_locked(folder: RunFolder, config: GenerateConfig, tasks: list[SampleTask], progress: bool) -> list[Path]:
    preflight(config.backend)  # before the header: a wrong --address leaves nothing behind
    settle_header(folder, config, tasks)
    remove_stale_temporaries(config.out)
    todo = [t for t in tasks if not sample_path(config.out, t.key, t.index).is_file()]
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc="generating samples", unit="sample",
               disable=not progress)
    try:
        if config.backend.name == "ray":
            shards = shards_of(todo, lambda t: t.key, config.backend.shard_size)
            for _, encoded in ray_map_shards(_encode_shard, config, shards, config.backend, config.workers):
                for key, index, data in encoded:
                    write_sample(sample_path(config.out, key, index), data)
                    bar.update()
        elif config.workers <= 1:
            writer = SampleWriter(config)
            try:
                for _ in writer.write_many(todo):
                    bar.update()
            finally:
                writer.close()
        else:
            # one object per run: a worker keeps its scene; with sequences one sequence per run, drawn once
            run_of = (lambda t: t.key) if config.sequences is None else (lambda t: (t.key, t.sequence))
            runs = shards_of(todo, run_of, POOL_RUN if config.sequences is None else config.frames)
            for n in local_map_unordered(_worker_write, runs, config.workers, _worker_init, (config,),
                                         what="sim.generate"):
                bar.update(n)
    finally:  # an error line starts on a line of its own, not after the bar
        bar.close()
    return [sample_path(config.out, t.key, t.index) for t in tasks]


CLI_ALIASES = {"camera_fovy_deg": ("--camera-fovy",), "n_ycb_occluders": ("--ycb-occluders",),
               "view.search_downscale": ("--search-downscale",), **BACKEND_FLAGS}
"""Short flags of the fields the docs name most (``--search-downscale`` for ``--view.search-downscale``)."""
CLI_SKIP = ("view.occluder_probability",)
"""Set by ``--occluder-probability`` instead."""


def build_parser() -> argparse.ArgumentParser:
    """``python -m sim.generate``'s flags: one per field of :class:`GenerateConfig`, nested ones dotted."""
    p = build_config_parser(GenerateConfig, "python -m sim.generate", __doc__, aliases=CLI_ALIASES, skip=CLI_SKIP)
    # not a GenerateConfig field: how a run shows its progress is not part of the dataset (dataset.json)
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="progress bar on stderr")
    return p


def parse_command(argv: Iterable[str] | None = None) -> tuple[GenerateConfig, bool]:
    """(the dataset's config, whether to show a progress bar) of a command line."""
    p = build_parser()
    a = p.parse_args(None if argv is None else list(argv))
    kwargs = parsed_fields(GenerateConfig, a, skip=CLI_SKIP)
    kwargs["objects"] = tuple(load_catalog().get(k).key for k in kwargs["objects"])  # KeyError: an unknown key
    return GenerateConfig(**kwargs), a.progress  # a ValueError (a setting out of range) is main's one error line


def parse_args(argv: Iterable[str] | None = None) -> GenerateConfig:
    """The dataset's config of a command line."""
    return parse_command(argv)[0]


def main(argv: Iterable[str] | None = None) -> int:
    try:
        config, progress = parse_command(argv)
    except (KeyError, *CLI_ERRORS) as exc:  # KeyError: an unknown --objects key
        return report_error(exc)
    try:
        with raise_on_sigterm():
            paths = generate(config, progress=progress)
    except CLI_ERRORS as exc:  # a refused resume, --out not writable, a full disk, a damaged asset
        return report_error(exc)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (raise_on_sigterm)
        print(f"interrupted: the samples already in {config.out} are complete and kept; run the same command "
              "again to go on", file=sys.stderr)
        return interrupt_exit_code(exc)
    print(f"{len(paths)} samples in {config.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
