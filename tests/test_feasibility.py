"""Feasibility of a grasp from the true mesh and the gripper: flagged for the reason that holds."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sim.physics.gripper import GripperConfig
from sim.tasks.feasibility import REASONS, grasp_feasibility, surface_samples


def _on_table(mesh: trimesh.Trimesh) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = -mesh.bounds[0][2]  # resting on the table plane z = 0
    return T


@pytest.mark.parametrize("extents, feasible, reason", [
    ((0.05, 0.05, 0.05), True, "feasible"),                # a 5 cm cube: pinch any two faces
    ((0.12, 0.12, 0.12), False, "wider_than_opening"),     # every pair of faces is 12 cm apart
    ((0.12, 0.12, 0.006), False, "table_blocks"),          # a 6 mm plate: only its thickness fits, from below
])
def test_boxes_are_flagged_for_the_reason_that_holds(extents, feasible, reason):
    mesh = trimesh.creation.box(extents)
    f = grasp_feasibility(mesh.vertices, mesh.faces, _on_table(mesh))
    assert (f.feasible, f.reason) == (feasible, reason) and reason in REASONS
    assert (f.candidates > 0) == (reason != "wider_than_opening")
    assert f == grasp_feasibility(mesh.vertices, mesh.faces, _on_table(mesh))  # seeded


def test_a_wider_gripper_reaches_the_big_cube():
    mesh = trimesh.creation.box((0.12, 0.12, 0.12))
    wide = GripperConfig(max_opening=0.16)
    assert grasp_feasibility(mesh.vertices, mesh.faces, _on_table(mesh), wide).feasible


def test_surface_samples_are_on_the_faces_with_their_normals():
    mesh = trimesh.creation.box((0.1, 0.06, 0.02))
    pts, nrm = surface_samples(mesh.vertices, mesh.faces, 2000, np.random.default_rng(0))
    assert np.allclose(np.abs(pts).max(axis=0), [0.05, 0.03, 0.01])
    on_top = np.isclose(pts[:, 2], 0.01)
    assert np.allclose(np.abs(nrm[on_top]), [0, 0, 1])
    # area-uniform: the two 10 x 6 cm faces hold 0.012 / 0.0184 of the area
    assert np.mean(np.isclose(np.abs(pts[:, 2]), 0.01)) == pytest.approx(0.012 / 0.0184, abs=0.04)
    with pytest.raises(ValueError, match="no surface area"):
        surface_samples(np.zeros((3, 3)), np.array([[0, 1, 2]]), 10, np.random.default_rng(0))


def test_summary_reports_feasible_trials_retention_and_out_of_reach_objects():
    from benchmarks.grasp.config import BenchmarkConfig, Condition
    from benchmarks.grasp.report import markdown, summarize

    conditions = tuple(Condition.parse(f"{s}/antipodal") for s in ("partial", "tiny", "oracle"))
    config = BenchmarkConfig(conditions=conditions, objects=("box", "plate"), trials_per_object=2)

    def rec(key, i, ok, feasible, reason):
        return {"object": key, "trial": i, "status": "ok", "split": "known", "upright": True,
                "feasibility": {"feasible": feasible, "reason": reason, "candidates": 1, "table_clear": 1},
                "conditions": {f"{s}/antipodal": {"success": ok[j], "failure_mode": "x"}
                               for j, s in enumerate(("partial", "tiny", "oracle"))}}

    records = [rec("box", 0, (False, True, True), True, "feasible"),
               rec("box", 1, (True, False, True), True, "feasible"),
               rec("plate", 0, (False, False, False), False, "table_blocks"),
               rec("plate", 1, (False, False, False), False, "table_blocks")]
    summary = summarize(config, records)
    assert summary["overall"]["feasible trials"]["oracle/antipodal"]["rate"] == 1.0
    assert summary["overall"]["all"]["oracle/antipodal"]["rate"] == 0.5
    assert summary["retention"]["tiny/antipodal"]["rate"] == 0.5  # of the 2 trials the oracle won
    assert summary["objects"]["plate"]["feasibility"] == {"n": 2, "feasible": 0, "reasons": {"table_blocks": 2}}
    text = markdown(summary)
    assert "out of reach in all 2 trials: `plate`" in text and REASONS["table_blocks"] in text


def test_headline_plot_is_written(tmp_path):
    from PIL import Image

    from benchmarks.grasp.report import plot_headline

    rate = {"n": 4, "successes": 2, "rate": 0.5, "ci95": [0.15, 0.85], "failure_modes": {}}
    labels = ["partial/antipodal", "tiny/antipodal", "oracle/antipodal"]
    summary = {"conditions": labels, "model": "tiny",
               "overall": {"all": dict.fromkeys(labels, rate), "feasible trials": dict.fromkeys(labels, rate)},
               "gap_closed": {"antipodal": {"all": 0.5, "feasible trials": 0.4}},
               "gap_closed_ci95": {"antipodal": {"all": {"ci95": [0.1, 0.9]}, "feasible trials": {"ci95": [0.0, 0.8]}}}}
    plot_headline(summary, tmp_path / "headline.png")
    assert Image.open(tmp_path / "headline.png").size[0] > 1000
