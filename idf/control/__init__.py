"""Controller cores (QP inverse kinematics, MPPI): pure maths, no transport."""
