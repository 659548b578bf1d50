"""Frames to positions: frame assembly, calibration, joint trf localization, its problem layout, flags, batch path."""
