"""Wrist pose sources behind one interface (`base.PoseSource`): Vive Tracker (openvr), libsurvive,
replay of a recorded pose stream, and a scripted source for the twin."""
