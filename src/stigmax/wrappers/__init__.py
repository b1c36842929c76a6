"""Wrappers keep the env API: frame stacking here, numpy adapters in ``pettingzoo``."""

from stigmax.wrappers.frame_stack import FrameStack

__all__ = ["FrameStack"]
