"""A Rerun recording of grasp trials, replayable in the viewer (``rerun OUT/recording.rrd``).

Layout (entity paths are reused by every trial, so the viewer's entity count stays flat however
many trials a run has):

* ``world``: z-up world frame, metres. ``world/camera`` (pose + pinhole of the OpenCV camera frame,
  RDF axes) with ``rgb``, ``depth`` and ``segmentation`` images at half the camera's resolution (each in
  its own 2D view; the 3D view shows the RGB image plane only, not the depth as a cloud);
  ``world/clouds/<source>`` the partial (orange, largest points), completed (green) and ground-truth
  (blue, smallest) clouds, each an entity of its own to toggle; ``world/object`` the object's pose over
  time with its (decimated) mesh, set to the trial's settled pose when the trial starts; ``world/occluder``
  the box, cylinder or YCB object that hid part of it from the camera (translucent), shown for the trial's
  first ``MOTION_START_S`` only, since it is parked before the hand moves;
  ``world/gripper`` the hand's pose, its palm and fingers, parked above the scene between executions;
  ``world/grasps/<source>_<planner>`` each condition's planned grasp, cleared when a trial starts, so a
  condition without a grasp shows none.
* ``trial/info``: a text log line per condition that starts with the outcome (failure mode), then the
  condition and the trial.
* ``plots/<condition>/lift``, ``plots/<condition>/opening``: object height above its start and finger
  opening (metres) while that condition executes; the series are cleared at the end of each execution, so
  a line does not run across the gap to the next one.

Timelines: ``replay_time`` (seconds, the blueprint's default) plays every condition of every trial back
to back, each in its own slot of ``SLOT_SECONDS`` placed by the trial's number (so the files of a resumed
run line up), the motion starting ``MOTION_START_S`` into the slot; ``trial`` (sequence: the trial's
position in the run) selects a trial; ``sim_time`` is the simulated time inside the condition.
One recording id per run (from its configuration), so the files of a resumed run
(``recording.rrd``, ``recording.1.rrd``, ...) open together as one recording.
"""

from __future__ import annotations

import errno
import hashlib
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import trimesh  # here, not at a trial's first mesh: trimesh's import swallows a Ctrl-C that lands during it

from benchmarks.grasp.runner import TrialTrace
from sim.assets import load_object
from tooling.files import atomic_path, write_error

SLOT_SECONDS = 10.0
"""Replay-timeline seconds per condition (a grasp's physics lasts ~7.4 s of simulated time)."""
MOTION_START_S = 0.5
"""Where a condition's motion starts in its slot: the first half second shows the settled state (object at its
pose, hand parked, the condition's grasp), so the frame at a slot's start is the state before anything moved."""
APP_ID = "hgac-grasp-benchmark"


def recording_id(identity: dict) -> str:
    return "hgac-grasp-" + hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]


def next_free_path(path: Path) -> Path:
    """``path`` if free, else ``stem.1.rrd``, ``stem.2.rrd``, ... (a resumed run adds a file, never overwrites)."""
    if not path.exists():
        return path
    i = 1
    while (p := path.with_name(f"{path.stem}.{i}{path.suffix}")).exists():
        i += 1
    return p


PARKED_HAND = (0.0, 0.0, 0.6)
"""Where the hand waits between executions (world, metres): above the scene, out of the clouds' way."""
SCENE_EYE = (0.32, -0.32, 0.26)
SCENE_LOOK_AT = (0.0, 0.0, 0.04)
"""The 3D view's starting eye and target (world, metres): ~0.5 m from the object, 30 degrees above the table,
so the object and its clouds fill the view; the viewer's own fit also takes in the parked hand and the camera."""


def _outcome_columns():
    """The outcomes list's columns: the log line first (it starts with the outcome), then its level; no time or
    entity columns (the line names the condition and the trial)."""
    import rerun.blueprint as rrb
    from rerun.blueprint.encodings import TextLogColumn, TimelineColumn

    return rrb.archetypes.TextLogColumns(
        timeline_columns=[TimelineColumn(t, visible=False) for t in ("replay_time", "trial", "sim_time", "log_time")],
        text_log_columns=[TextLogColumn("Body"), TextLogColumn("LogLevel"), TextLogColumn("EntityPath", visible=False)])


def blueprint():
    import rerun.blueprint as rrb

    images = [rrb.Spatial2DView(origin="world/camera", name=name, contents=[f"+ world/camera/{name}"])
              for name in ("rgb", "depth", "segmentation")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="scene",
                              contents=["+ world/**", "- world/camera/depth", "- world/camera/segmentation"],
                              eye_controls=rrb.EyeControls3D(kind="Orbital", position=SCENE_EYE,
                                                             look_target=SCENE_LOOK_AT, eye_up=(0.0, 0.0, 1.0))),
            rrb.Vertical(
                rrb.Tabs(*images, name="camera"),
                rrb.TimeSeriesView(origin="plots", name="lift and opening (m)"),
                rrb.TextLogView(origin="trial", name="outcomes", columns=_outcome_columns()),
                row_shares=[3, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="expanded", timeline="replay_time", loop_mode="off"),
        rrb.BlueprintPanel(state="collapsed"),  # the views get the width; both panels open with one click
        rrb.SelectionPanel(state="collapsed"),
    )


_COLORS = {"partial": [255, 140, 0], "oracle": [0, 160, 255]}
_MODEL_COLOR = [60, 200, 90]
_RADII = {"partial": 0.0022, "oracle": 0.0008}  # the sparse partial on top, the dense truth underneath
_MODEL_RADIUS = 0.0014
_OCCLUDER_COLOR = [120, 120, 255, 90]  # translucent: the clouds behind it stay visible


class TrialRecorder:
    """Logs trials to an ``.rrd`` file (or a live viewer) through its own recording stream."""

    def __init__(self, path: Path | None, identity: dict, gripper_config, spawn: bool = False):
        import rerun as rr

        self.rr = rr
        self.stream = rr.RecordingStream(APP_ID, recording_id=recording_id(identity))
        self.path = None
        if spawn:
            self.stream.spawn()
        self.repaired: list[Path] = []
        if path is not None:
            self.path = next_free_path(Path(path))  # a part of its own (repairs rewrite parts in place)
            self.repaired = repair_cut_parts(Path(path))  # an earlier run's part cut short by a full disk
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.stream.save(str(self.path), default_blueprint=blueprint())
        elif spawn:
            self.stream.send_blueprint(blueprint())
        self.gripper = gripper_config
        self.slot = 0
        self.labels = list(identity.get("conditions", []))
        self.conditions_per_trial = max(1, len(self.labels))
        self._object = None
        self._meshes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._log_gripper_geometry()

    def __enter__(self) -> TrialRecorder:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(quiet=exc_type is not None)  # a failing run's own error is the one to report

    def close(self, quiet: bool = False) -> None:
        """Flush and finish the file. A write that failed (a full disk: Rerun writes from a thread of its own and
        reports only here) is an ``OSError`` naming the file, the free space and how to go on; ``quiet`` (the
        run is failing already) drops it so the first error is the one reported."""
        try:
            self.stream.flush()
            if self.path is not None:
                self.stream.disconnect()
        except Exception as exc:
            if quiet:
                return
            if self.path is None:
                raise
            cut = OSError(errno.ENOSPC if shutil.disk_usage(self.path.parent).free < 16 * 2**20 else errno.EIO,
                          str(exc))
            raise write_error(self.path, cut, "the recording was cut short. Free some space and run the same command "
                              "again: the finished trials are kept, the part cut short is rewritten as a valid file "
                              "up to the cut, and the recording goes on in "
                              f"{next_free_path(self.path).name}; or pass --no-rerun") from exc

    # --------------------------------------------------------------------------------------- static parts
    def _log_gripper_geometry(self) -> None:
        rr, g = self.rr, self.gripper
        boxes = g.collision_boxes(g.max_opening)
        palm = boxes[0]
        self.stream.log("world/gripper/palm", rr.Boxes3D(centers=[(palm[0] + palm[1]) / 2],
                                                         half_sizes=[(palm[1] - palm[0]) / 2],
                                                         colors=[[200, 200, 215]], fill_mode="solid"), static=True)
        t = g.finger_thickness + g.pad_thickness
        for side, sign in (("left", 1.0), ("right", -1.0)):
            # finger geometry in the finger's own frame: pad face at x = 0, pointing at the other finger
            self.stream.log(f"world/gripper/{side}/finger", rr.Boxes3D(
                centers=[[sign * t / 2, 0, g.finger_length / 2]],
                half_sizes=[[t / 2, g.finger_width / 2, g.finger_length / 2]],
                colors=[[90, 90, 100]], fill_mode="solid"), static=True)

    def _object_mesh(self, key: str):
        if key not in self._meshes:
            a = load_object(key)
            verts, faces = a.surface_vertices, a.surface_faces
            try:
                m = trimesh.Trimesh(verts, faces, process=False).simplify_quadric_decimation(face_count=2000)
                verts, faces = np.asarray(m.vertices), np.asarray(m.faces)
            except Exception:  # decimation is cosmetic: keep the full mesh if it is unavailable
                pass
            self._meshes[key] = (verts.astype(np.float32), faces.astype(np.uint32))
        return self._meshes[key]

    # --------------------------------------------------------------------------------------- per trial
    def log_trial(self, record: dict, trace: TrialTrace | None, trial_number: int) -> None:
        rr, s = self.rr, self.stream
        self.slot = trial_number * self.conditions_per_trial
        s.set_time("trial", sequence=trial_number)
        s.set_time("replay_time", duration=self.slot * SLOT_SECONDS)
        s.set_time("sim_time", duration=0.0)
        header = f"{record['object']} trial {record['trial']} (seed {record['seed']})"
        for label in self.labels:  # no grasp of an earlier trial stays on screen
            entity = "world/grasps/" + label.replace("/", "_")
            s.log(entity, rr.Clear(recursive=False))
            s.log(f"{entity}/axes", rr.Clear(recursive=False))
        self._park_hand()
        if record["status"] != "ok" or trace is None:
            s.log("trial/info", rr.TextLog(f"crashed | {header}: {record.get('error', 'no trace')}", level="ERROR"))
            for source in dict.fromkeys(label.split("/")[0] for label in self.labels):
                s.log(f"world/clouds/{source}", rr.Clear(recursive=False))
            self.slot += 1
            return
        self._log_observation(trace)
        if self._object != record["object"]:
            v, f = self._object_mesh(record["object"])
            s.log("world/object/mesh", rr.Mesh3D(vertex_positions=v, triangle_indices=f,
                                                 albedo_factor=[200, 200, 200, 140]))
            self._object = record["object"]
        pose = record["object_pose"]  # the settled pose every condition starts from
        s.log("world/object", rr.Transform3D(translation=pose["position"], mat3x3=np.array(pose["rotation"])))
        for source, cloud in trace.clouds.items():
            s.log(f"world/clouds/{source}", rr.Points3D(cloud, colors=_COLORS.get(source, _MODEL_COLOR),
                                                        radii=_RADII.get(source, _MODEL_RADIUS)))
        self._log_occluder(trace.occluder)
        # the occluder only hid the object from the camera: it is parked before the hand moves
        s.set_time("replay_time", duration=self.slot * SLOT_SECONDS + MOTION_START_S)
        self._clear_occluder()
        for label in sorted(record["conditions"], key=self._slot_order):
            self._log_condition(header, label, record["conditions"][label], trace, pose)

    def _slot_order(self, label: str) -> int:
        """Slots follow the run's condition order, whatever order a record lists them in."""
        return self.labels.index(label) if label in self.labels else len(self.labels)

    def _clear_occluder(self) -> None:
        for entity in ("world/occluder", "world/occluder/shape"):
            self.stream.log(entity, self.rr.Clear(recursive=False))

    def _log_occluder(self, occluder) -> None:
        rr, s = self.rr, self.stream
        self._clear_occluder()  # the shape may change kind (box, cylinder, mesh) from trial to trial
        if occluder is None:
            return
        s.log("world/occluder", rr.Transform3D(translation=occluder.position, mat3x3=np.array(occluder.rotation)))
        color = _OCCLUDER_COLOR
        if occluder.kind == "box":
            s.log("world/occluder/shape", rr.Boxes3D(half_sizes=[occluder.half_size], colors=[color],
                                                     fill_mode="solid"))
        elif occluder.kind == "cylinder":
            radius, half_height = occluder.half_size
            s.log("world/occluder/shape", rr.Cylinders3D(lengths=[2 * half_height], radii=[radius], colors=[color],
                                                         fill_mode="solid"))
        else:
            v, f = self._object_mesh(occluder.key)
            s.log("world/occluder/shape", rr.Mesh3D(vertex_positions=v, triangle_indices=f, albedo_factor=color))

    def _park_hand(self) -> None:
        rr, s = self.rr, self.stream
        s.log("world/gripper", rr.Transform3D(translation=PARKED_HAND, mat3x3=np.eye(3)))
        half = self.gripper.max_opening / 2
        s.log("world/gripper/left", rr.Transform3D(translation=[half, 0, 0]))
        s.log("world/gripper/right", rr.Transform3D(translation=[-half, 0, 0]))

    def _log_observation(self, trace: TrialTrace, step: int = 2) -> None:
        """The camera and its images, subsampled by ``step`` (2: half resolution keeps the file small; the clouds
        carry the full detail; 1 for images subsampled already, with their own ``K``)."""
        rr, s = self.rr, self.stream
        h, w = trace.depth.shape
        K = trace.K.copy()
        # pixel u of the subsampled image is pixel step*u of the full one (centres at u + 0.5)
        K[:2, :2] /= step
        K[:2, 2] = K[:2, 2] / step + 0.5 * (1 - 1 / step)
        T = trace.T_world_camera
        # the recorded images are those of the OpenCV camera frame: RDF axes
        s.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        s.log("world/camera", rr.Pinhole(image_from_camera=K, resolution=[w // step, h // step],
                                          camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1))
        s.log("world/camera/rgb", rr.Image(np.ascontiguousarray(trace.rgb[::step, ::step])).compress(jpeg_quality=85))
        depth_mm = np.clip(np.round(trace.depth[::step, ::step] * 1000), 0, 65535).astype(np.uint16)
        depth_mm[depth_mm > 3000] = 0  # background beyond the table: no reading
        s.log("world/camera/depth", rr.DepthImage(depth_mm, meter=1000.0))
        s.log("world/camera/segmentation", rr.SegmentationImage(trace.segmentation[::step, ::step].astype(np.uint8)))

    def _log_condition(self, header: str, label: str, result: dict, trace: TrialTrace, pose: dict) -> None:
        rr, s = self.rr, self.stream
        s.set_time("replay_time", duration=self.slot * SLOT_SECONDS)
        s.set_time("sim_time", duration=0.0)
        entity = "world/grasps/" + label.replace("/", "_")
        outcome = result["failure_mode"]
        level = "INFO" if result.get("success") else "WARN"
        detail = result.get("outcome", {}).get("detail", result.get("error", ""))
        s.log("trial/info", rr.TextLog(f"{outcome} | {label} | {header}" + (f" | {detail}" if detail else ""),
                                       level=level))
        # every condition starts from the settled state: the object back at its pose, the hand parked
        s.log("world/object", rr.Transform3D(translation=pose["position"], mat3x3=np.array(pose["rotation"])))
        self._park_hand()
        grasp = result.get("grasp")
        if grasp is not None:
            s.log(entity, rr.Transform3D(translation=grasp["position"], mat3x3=np.array(grasp["rotation"])))
            s.log(f"{entity}/axes", rr.TransformAxes3D(0.04))
        motion = trace.motion.get(label)
        if motion is None or len(motion["t"]) == 0:
            self.slot += 1
            return
        plots = "plots/" + label.replace("/", "_")
        start = self.slot * SLOT_SECONDS + MOTION_START_S
        z0 = float(motion["object_pos"][0, 2])
        t0 = float(motion["t"][0])
        for k in range(len(motion["t"])):
            t = float(motion["t"][k]) - t0
            s.set_time("replay_time", duration=start + t)
            s.set_time("sim_time", duration=t)
            hq = motion["hand_quat_wxyz"][k]
            oq = motion["object_quat_wxyz"][k]
            s.log("world/gripper", rr.Transform3D(translation=motion["hand_pos"][k],
                                                  quaternion=rr.Quaternion(xyzw=[hq[1], hq[2], hq[3], hq[0]])))
            half = float(motion["opening"][k]) / 2
            s.log("world/gripper/left", rr.Transform3D(translation=[half, 0, 0]))
            s.log("world/gripper/right", rr.Transform3D(translation=[-half, 0, 0]))
            s.log("world/object", rr.Transform3D(translation=motion["object_pos"][k],
                                                 quaternion=rr.Quaternion(xyzw=[oq[1], oq[2], oq[3], oq[0]])))
            s.log(f"{plots}/lift", rr.Scalars(float(motion["object_pos"][k, 2]) - z0))
            s.log(f"{plots}/opening", rr.Scalars(2 * half))
        s.set_time("replay_time", duration=start + t + 1e-3)
        for series in ("lift", "opening"):  # the line ends with the execution
            s.log(f"{plots}/{series}", rr.Clear(recursive=False))
        self._park_hand()
        self.slot += 1


class RoundRecorder(TrialRecorder):
    """Logs clutter rounds (``benchmarks.grasp --scene packed|pile``) with the trials' stream, blueprint, camera
    images and gripper. Per round, condition and step, one ``SLOT_SECONDS`` slot of ``replay_time`` (``trial`` is
    the round's number) shows the step's view (``world/camera``: RGB, depth and the instance masks), every object
    present at its pose (``world/objects/<i>``, its mesh), each seen object's cloud of the condition's source
    (``world/clouds/<source>/<i>``), the grasp executed (``world/grasps/<source>_<planner>``, the hand posed at it)
    and a ``trial/info`` line starting with the outcome. An object removed leaves the view; a condition's slots
    start from the round's first scene again."""

    def __init__(self, path: Path | None, identity: dict, gripper_config, n_objects: int, spawn: bool = False):
        super().__init__(path, identity, gripper_config, spawn=spawn)
        self.n_objects = n_objects
        self.steps_per_condition = 2 * n_objects + 2  # a round's most steps (sim.tasks.clutter)

    def log_round(self, record: dict, trace: dict | None) -> None:
        """Round ``record`` with its ``trace`` (per condition label, its steps' ``StepTrace``)."""
        rr, s = self.rr, self.stream
        r = int(record["round"])
        s.set_time("trial", sequence=r)
        s.set_time("sim_time", duration=0.0)
        objects = record["objects"]
        for c, label in enumerate(sorted(record["conditions"], key=self._slot_order)):
            rec = record["conditions"][label]
            steps = {t.step: t for t in (trace or {}).get(label, [])}
            source = label.split("/")[0]
            entity = "world/grasps/" + label.replace("/", "_")
            first = (r * len(self.labels) + c) * self.steps_per_condition
            s.set_time("replay_time", duration=first * SLOT_SECONDS)
            for i, key in enumerate(objects):  # every condition starts from the round's saved scene
                if i in record["present"]:
                    v, f = self._object_mesh(key)
                    s.log(f"world/objects/{i}/mesh", rr.Mesh3D(vertex_positions=v, triangle_indices=f,
                                                               albedo_factor=[200, 200, 200, 140]))
            for k, step in enumerate(rec["steps"]):
                s.set_time("replay_time", duration=(first + k) * SLOT_SECONDS)
                for other in self.labels:
                    for e in ("world/grasps/" + other.replace("/", "_"),
                              "world/grasps/" + other.replace("/", "_") + "/axes"):
                        s.log(e, rr.Clear(recursive=False))
                for src in dict.fromkeys(lab.split("/")[0] for lab in self.labels):
                    for i in range(len(objects)):
                        s.log(f"world/clouds/{src}/{i}", rr.Clear(recursive=False))
                self._park_hand()
                t = steps.get(step["step"])
                header = f"{record['scene']} round {r} step {step['step']}"
                detail = step.get("object") or "no grasp found"
                s.log("trial/info", rr.TextLog(f"{step['outcome']} | {label} | {header} | {detail}",
                                               level="INFO" if step.get("success") else "WARN"))
                if t is None:
                    continue
                self._log_observation(t, step=1)
                for i in range(len(objects)):
                    if i in t.present:
                        q = t.poses[i, 3:]
                        s.log(f"world/objects/{i}", rr.Transform3D(
                            translation=t.poses[i, :3], quaternion=rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]])))
                    else:
                        for e in (f"world/objects/{i}", f"world/objects/{i}/mesh"):
                            s.log(e, rr.Clear(recursive=False))
                for i, cloud in t.clouds.items():
                    s.log(f"world/clouds/{source}/{i}", rr.Points3D(cloud, colors=_COLORS.get(source, _MODEL_COLOR),
                                                                    radii=_RADII.get(source, _MODEL_RADIUS)))
                g = t.grasp
                if g is None:
                    continue
                s.log(entity, rr.Transform3D(translation=g["position"], mat3x3=np.array(g["rotation"])))
                s.log(f"{entity}/axes", rr.TransformAxes3D(0.04))


# ------------------------------------------------------------------------------------------- reading back
def recording_parts(path: Path) -> list[Path]:
    """``recording.rrd`` and the parts a resumed run added (``recording.1.rrd``, ...), in order."""
    path = Path(path)
    parts = [path] if path.is_file() else []
    i = 1
    while (p := path.with_name(f"{path.stem}.{i}{path.suffix}")).is_file():
        parts.append(p)
        i += 1
    return parts


def is_cut_short(path: Path) -> bool:
    """Whether a recording file lacks its footer (its writer stopped before finishing it: a full disk, a kill)."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        RrdReader(path)
    return any("no footer" in str(w.message) for w in caught)


def repair_cut_parts(path: Path) -> list[Path]:
    """Rewrite every part of ``path``'s recording that was cut short as a valid file holding what it has up to
    the cut (its recording's complete chunks; the blueprint travels in the next part), atomically. Returns the
    parts repaired."""
    from rerun.chunk import RrdReader

    repaired = []
    for part in recording_parts(path):
        if not is_cut_short(part):
            continue
        reader = RrdReader(part)
        stores = reader.recordings()
        with atomic_path(part) as tmp:
            if stores:
                reader.stream(store=stores[0]).collect().write_rrd(
                    tmp, application_id=stores[0].application_id, recording_id=stores[0].recording_id)
        repaired.append(part)
    return repaired


def read_entity(paths: list[Path], entity: str) -> list[dict]:
    """Every row logged to ``entity`` (e.g. ``"/trial/info"``) in the recording files, read back with Rerun's
    own reader (``rerun.chunk.RrdReader``), sorted by replay time.

    Each row is a dict: ``replay_time`` (seconds; ``None`` for static data) and one entry per component column
    by its Rerun name (``"TextLog:text"``, ``"Transform3D:translation"``, ``"Clear:is_recursive"``, ...), each
    the component's list of values for that row, or ``None`` where the row does not set it. Rows at the same
    time keep the order they were logged in (the later one is what the viewer shows). ``Transform3D:mat3x3``
    is column-major: ``np.reshape(v, (3, 3)).T`` is the rotation.
    """
    from rerun.chunk import RrdReader

    entity = "/" + entity.lstrip("/")
    rows: list[dict] = []
    for path in paths:
        for chunk in RrdReader(path).stream():
            if chunk.entity_path != entity:
                continue
            batch = chunk.to_record_batch()
            names = batch.schema.names
            times = (batch.column("replay_time").cast("int64").to_pylist() if "replay_time" in names
                     else [None] * batch.num_rows)
            row_ids = batch.column("rerun.controls.RowId").to_pylist()  # time-ordered ids: log order
            components = {n: batch.column(n).to_pylist() for n in names if ":" in n}
            for k, t in enumerate(times):
                row = {"replay_time": None if t is None else t / 1e9, "_row_id": row_ids[k]}
                row.update({n: values[k] for n, values in components.items()})
                rows.append(row)
    rows.sort(key=lambda r: (-1.0 if r["replay_time"] is None else r["replay_time"], r["_row_id"]))
    for row in rows:
        del row["_row_id"]
    return rows


def condition_slots(paths: list[Path]) -> list[dict]:
    """The condition slots of a recording, from its ``trial/info`` lines: ``replay_time`` (the slot's start,
    seconds), ``outcome``, ``condition``, ``object`` and ``trial`` (the trial's index for its object)."""
    slots = []
    for row in read_entity(paths, "trial/info"):
        text = (row.get("TextLog:text") or [""])[0]
        fields = [f.strip() for f in text.split("|")]
        if len(fields) < 3 or " trial " not in fields[2]:
            continue  # a crashed trial's line names no condition
        obj, _, rest = fields[2].partition(" trial ")
        slots.append({"replay_time": row["replay_time"], "outcome": fields[0], "condition": fields[1],
                      "object": obj, "trial": int(rest.split()[0])})
    return slots
