"""Calibration (Sec. 6): camera intrinsics and pose from ChArUco views, colour correction from a
ColorChecker, albedo scale from a diffuse patch, per-LED power from OLAT images; one calibration.json."""
