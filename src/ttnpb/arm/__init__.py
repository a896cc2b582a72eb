"""The arm's model, below the simulator and the robots: DH kinematics, joint limits, the pad frame and
pose targets."""
