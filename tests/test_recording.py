"""What the Rerun recording of a trial contains: each trial's state at its start, grasps only where planned,
plots that end with their execution, and the blueprint's views (a spy stream records every call)."""

from __future__ import annotations

import numpy as np
import pytest

rr = pytest.importorskip("rerun")

from benchmarks.grasp.recording import PARKED_HAND, SLOT_SECONDS, TrialRecorder, blueprint  # noqa: E402
from benchmarks.grasp.runner import TrialTrace  # noqa: E402
from sim.physics.gripper import GripperConfig  # noqa: E402


class SpyStream:
    """Stands in for ``rr.RecordingStream``: keeps ``(replay_time, entity, archetype)`` of every log call."""

    def __init__(self):
        self.now = {}
        self.calls = []

    def set_time(self, timeline, sequence=None, duration=None):
        self.now[timeline] = sequence if sequence is not None else duration

    def log(self, entity, archetype, static=False):
        self.calls.append((None if static else self.now.get("replay_time"), entity, archetype))

    def at(self, entity, kind, t=None):
        return [a for time, e, a in self.calls if e == entity and isinstance(a, kind) and (t is None or time == t)]


def _trace(labels):
    motion = {lab: {"t": np.linspace(0, 1, 5), "hand_pos": np.zeros((5, 3)),
                    "hand_quat_wxyz": np.tile([1, 0, 0, 0], (5, 1)),
                    "opening": np.full(5, 0.05), "object_pos": np.tile([0.01, 0.02, 0.03], (5, 1)),
                    "object_quat_wxyz": np.tile([1, 0, 0, 0], (5, 1))} for lab in labels}
    return TrialTrace(rgb=np.zeros((8, 8, 3), np.uint8), depth=np.ones((8, 8)), segmentation=np.zeros((8, 8), np.int32),
                      K=np.eye(3), T_world_camera=np.eye(4), partial=np.zeros((4, 3)), complete=np.zeros((4, 3)),
                      clouds={"partial": np.zeros((4, 3)), "oracle": np.ones((4, 3))}, motion=motion)


def _record(trial, grasp_for):
    pose = {"position": [0.1 * (trial + 1), 0.0, 0.05], "rotation": np.eye(3).tolist()}
    conditions = {}
    for lab in ("partial/antipodal", "oracle/antipodal"):
        planned = lab in grasp_for
        conditions[lab] = {"success": planned, "failure_mode": "success" if planned else "no_grasp_found",
                           "grasp": {"position": [0, 0, 0.1], "rotation": np.eye(3).tolist()} if planned else None}
    return {"object": "025_mug", "trial": trial, "seed": trial, "status": "ok", "object_pose": pose,
            "conditions": conditions}


def test_each_trial_starts_from_its_own_state_and_shows_only_its_grasps(monkeypatch):
    recorder = TrialRecorder(None, {"conditions": ["partial/antipodal", "oracle/antipodal"]}, GripperConfig())
    spy = recorder.stream = SpyStream()
    monkeypatch.setattr(recorder, "_object_mesh", lambda key: (np.zeros((3, 3), np.float32), np.array([[0, 1, 2]])))
    first, second = _record(0, {"oracle/antipodal"}), _record(1, set())
    recorder.log_trial(first, _trace(["oracle/antipodal"]), 0)
    recorder.log_trial(second, _trace([]), 1)
    start = 2 * SLOT_SECONDS  # trial 1's first slot
    # the object is placed at the trial's settled pose when the trial starts (not left where trial 0 lifted it)
    poses = spy.at("world/object", rr.Transform3D, start)
    settled = second["object_pose"]["position"]
    assert poses and np.allclose(poses[-1].translation.as_arrow_array().to_pylist()[0], settled)
    # every grasp of trial 0 is cleared then; a condition without a grasp logs no axes at all
    assert spy.at("world/grasps/oracle_antipodal/axes", rr.Clear, start)
    assert spy.at("world/grasps/oracle_antipodal/axes", rr.TransformAxes3D, 1 * SLOT_SECONDS)
    assert not spy.at("world/grasps/partial_antipodal/axes", rr.TransformAxes3D)
    # the hand is parked at the trial's start, and the outcome leads each log line
    hand = spy.at("world/gripper", rr.Transform3D, start)
    assert hand and np.allclose(hand[-1].translation.as_arrow_array().to_pylist()[0], PARKED_HAND)
    lines = [a.text.as_arrow_array().to_pylist()[0] for a in spy.at("trial/info", rr.TextLog)]
    assert lines[0].startswith("no_grasp_found | partial/antipodal | 025_mug trial 0")
    # the plots of an execution are cleared right after it: no line across to the next slot
    clears = [t for t, e, a in spy.calls if e == "plots/oracle_antipodal/lift" and isinstance(a, rr.Clear)]
    assert clears and SLOT_SECONDS < clears[0] < 2 * SLOT_SECONDS


def test_blueprint_views():
    import rerun.blueprint as rrb

    bp = blueprint()
    views = []

    def walk(node):
        for child in getattr(node, "contents", None) or []:
            if isinstance(child, rrb.View):
                views.append(child)
            walk(child)

    walk(bp.root_container)
    names = {v.name for v in views}
    assert {"scene", "rgb", "depth", "segmentation", "lift and opening (m)", "outcomes"} <= names
    scene = next(v for v in views if v.name == "scene")
    assert "- world/camera/depth" in scene.contents  # the depth is not projected over the 3D scene
    assert bp.time_panel.timeline == "replay_time"  # the timeline that plays the trials back to back
