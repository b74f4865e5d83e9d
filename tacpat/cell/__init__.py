"""The robot cell: 3D camera, robot, gripper, shadow boxes (simulated by default)."""
