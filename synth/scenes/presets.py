"""Default scene recipes per furniture type (furniture against the back wall, occluders in front)."""
from __future__ import annotations

from synth.scenes.recipes import FURNITURE_TYPES, Occluder, Room, SceneRecipe

__all__ = ["default_recipe"]


def default_recipe(furniture_type: str, occluders: bool = True) -> SceneRecipe:
    """A ready-to-build recipe: ``furniture_type`` in FURNITURE_TYPES, default dimensions.

    The furniture stands near the back wall (-y) facing +y; with ``occluders`` a table
    stands in front of it and a cabinet and a box to the side.
    """
    if furniture_type not in FURNITURE_TYPES:
        raise ValueError(f"furniture_type: expected one of {sorted(FURNITURE_TYPES)}, got {furniture_type!r}")
    furniture = FURNITURE_TYPES[furniture_type]()
    room = Room(size=(5.0, 4.5), walls=("back", "left"))
    # Furniture origin: its footprint centre, placed so its back clears the back wall by 0.1 m.
    half_depth = {
        "sofa": lambda f: f.depth / 2, "bed": lambda f: f.length / 2, "stool": lambda f: f.radius,
        "beanbag": lambda f: f.radius_y, "slab": lambda f: f.size[1] / 2,
    }[furniture_type](furniture)
    y = -room.size[1] / 2 + room.thickness + 0.1 + half_depth
    occ = ()
    if occluders:
        occ = (
            Occluder("table", (0.0, y + half_depth + 0.9), size=(0.9, 0.5, 0.45)),
            Occluder("cabinet", (-1.9, -0.6), yaw=1.5707963267948966),
            Occluder("box", (1.6, y + half_depth + 0.5), yaw=0.4),
        )
    return SceneRecipe(furniture, room, occ, position=(0.0, y))
