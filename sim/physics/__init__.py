"""The simulated world: the MuJoCo scene of one YCB object on a table with occluders and a camera
(:mod:`.scene`), the parallel-jaw gripper (:mod:`.gripper`) and the solver settings (:mod:`.settings`).
Built programmatically with ``MjSpec`` from the assets of :mod:`sim.assets`."""
