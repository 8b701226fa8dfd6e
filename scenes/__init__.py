"""Scenes: specs, true optics, board poses, the Mitsuba renderer and the capture cache."""
