"""Geometry: cameras and conventions, capture readers, RGB-D processing,
labels and synthetic scenes (see DESIGN.md in this folder)."""

from .camera import Camera, Distortion, Rays
from .frame import Frame, FrameFiles
from .scene import FrameRecord, Scene, SkippedFrame

__all__ = ["Camera", "Distortion", "Rays", "Frame", "FrameFiles", "FrameRecord", "Scene", "SkippedFrame"]
