"""Model layer: the rig (setup, observations), its kinematics, the problem's variables and
chains, size limits."""
