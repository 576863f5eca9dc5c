"""The grasp task: the task itself (:mod:`.task`: scene builder, episode setup, observation, verdict, which the
benchmark and the env share), what a trial is and its physics (:mod:`.trials`), how a grasp is executed and judged
(:mod:`.execution`), which trials any grasp of the gripper could win (:mod:`.feasibility`), the benchmark's
protocols (:mod:`.protocols`) and the Gymnasium environment (:mod:`.env`, ``hgac/YCBGrasp-v0``). Planners live
apart, in :mod:`sim.planning`."""
