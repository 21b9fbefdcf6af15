"""Procedural scene library: furniture recipes, tetrahedral soft parts, rest scene meshes.

Typical use::

    from synth.scenes import SceneRecipe, Sofa, build_scene
    build = build_scene(SceneRecipe(Sofa()), edge_length=0.03)
    build.mesh            # mcd.io.structures.SceneMesh, world frame, z up
    build.soft_parts      # one MuJoCo flex each (synth.physics.mjcf.scene_to_mjcf)
    build.supports["seat"]
"""
from synth.scenes.build import Pose, RigidPart, SceneBuild, SoftPart, SupportSurface, build_scene
from synth.scenes.recipes import (
    FURNITURE_TYPES, MATERIAL_RANGES, Beanbag, Bed, MaterialRange, Occluder, Room, SceneRecipe, Slab,
    SoftMaterial, Sofa, Stool,
)
from synth.scenes.presets import default_recipe

__all__ = [
    "Pose", "RigidPart", "SceneBuild", "SoftPart", "SupportSurface", "build_scene",
    "FURNITURE_TYPES", "MATERIAL_RANGES", "Beanbag", "Bed", "MaterialRange", "Occluder", "Room",
    "SceneRecipe", "Slab", "SoftMaterial", "Sofa", "Stool", "default_recipe",
]
