"""The simulated UR5: MJCF model, controller-level arm, kinematics, safety and the reacher task."""
