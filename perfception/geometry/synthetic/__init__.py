"""Deterministic synthetic scenes: rooms in the ScanNet layout and
object-centric scenes in the NeRF layout, rendered exactly by ray casting."""

from .export import generate_object, generate_room, render_views, write_nerf_scene, write_scannet_export
from .objects import FAMILIES, ObjectConfig, make_object_world, sphere_cameras
from .raycast import Raycaster, View
from .room import RoomConfig, make_room, room_trajectory
from .world import Material, World, WorldObject

__all__ = [
    "generate_object",
    "generate_room",
    "render_views",
    "write_nerf_scene",
    "write_scannet_export",
    "FAMILIES",
    "ObjectConfig",
    "make_object_world",
    "sphere_cameras",
    "Raycaster",
    "View",
    "RoomConfig",
    "make_room",
    "room_trajectory",
    "Material",
    "World",
    "WorldObject",
]
