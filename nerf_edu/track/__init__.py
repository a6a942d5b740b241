"""Tracking a face in a video (work in progress)."""
