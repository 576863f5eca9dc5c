"""What the robot sees: rendering (:mod:`.render`), the RealSense-style depth noise (:mod:`.noise`), one RGB-D
observation and its clouds (:mod:`.observe`) and the seeded choice of a view with occluders (:mod:`.views`)."""
