"""Frames, videos and the live viewer."""
