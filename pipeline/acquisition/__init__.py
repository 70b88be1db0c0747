"""Acquisition: cameras (virtual and OpenCV), built-in samples, pixel geometry, HDR, sessions, capture.

Interface D of the cross-team contract. Nothing here imports Qt; long jobs are generators
(``run_capture``) that a studio worker thread drives.
"""
