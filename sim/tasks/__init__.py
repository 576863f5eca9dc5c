"""The grasp task: what a trial is (:mod:`.trials`), how a grasp is executed and judged (:mod:`.execution`),
which trials any grasp of the gripper could win (:mod:`.feasibility`) and the Gymnasium environment
(:mod:`.env`, ``hgac/YCBGrasp-v0``). Planners live apart, in :mod:`sim.planning`."""
