"""UR5e arm: kinematics (ours, from the DH table), the ur-rtde driver, and the UR controller twin."""
