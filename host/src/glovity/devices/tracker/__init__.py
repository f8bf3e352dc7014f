"""Wrist pose sources behind one interface (`base.PoseSource`): Vive Tracker (openvr, by serial),
libsurvive (pysurvive), replay of a recorded pose stream, and a scripted source for the twin;
`frames` converts OpenVR's +Y-up poses for the arm path."""
