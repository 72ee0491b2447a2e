"""The object and room catalogue of the procedural house benchmark.

Every landmark category has its own shape (a few MJCF primitives: boxes, spheres, capsules and
ellipsoids, never cylinders, which `mjx.ray` does not see), its own size range and its own colour
palette; every room type has its own wall and floor colours and its typical furniture. The words
here are the ones the annotator and the speakers use, so a colour word always names a real RGB
value.
"""

from __future__ import annotations

import dataclasses

# Colour words and the RGB values they name (linear 0..1). Wall, floor and object colours all
# come from this table, so that "the red sofa" is red in the rendered frames.
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.80, 0.15, 0.15),
    "blue": (0.15, 0.30, 0.80),
    "green": (0.20, 0.65, 0.25),
    "yellow": (0.90, 0.80, 0.20),
    "orange": (0.95, 0.55, 0.15),
    "purple": (0.55, 0.25, 0.70),
    "pink": (0.95, 0.60, 0.70),
    "brown": (0.50, 0.33, 0.18),
    "black": (0.08, 0.08, 0.08),
    "white": (0.95, 0.95, 0.95),
    "grey": (0.55, 0.55, 0.55),
    "beige": (0.85, 0.78, 0.62),
    "teal": (0.15, 0.60, 0.60),
    "cream": (0.98, 0.94, 0.80),
    "navy": (0.10, 0.12, 0.40),
    "olive": (0.45, 0.50, 0.15),
    "tan": (0.78, 0.65, 0.45),
    "silver": (0.75, 0.75, 0.78),
}

# Geom types, in the order the MJCF template lays them out.
BOX, SPHERE, CAPSULE, ELLIPSOID = "box", "sphere", "capsule", "ellipsoid"
GEOM_TYPES = (BOX, SPHERE, CAPSULE, ELLIPSOID)


@dataclasses.dataclass(frozen=True)
class Part:
    """One primitive of an object, in the object's frame (x forward, y left, z up, metres).

    `pos` and `size` are fractions of the object's sampled (length, depth, height) so that one
    recipe serves every instance; sizes are MuJoCo half-sizes (box), radius (sphere), radius and
    half-length (capsule), or semi-axes (ellipsoid), all scaled the same way.
    """

    shape: str
    pos: tuple[float, float, float]  # centre, as fractions of (L, D, H)
    size: tuple[float, float, float]  # half-extents as fractions of (L, D, H); see above


@dataclasses.dataclass(frozen=True)
class Category:
    """A landmark category: its shape, size range (L, D, H in metres) and colour palette."""

    name: str
    parts: tuple[Part, ...]
    size_min: tuple[float, float, float]
    size_max: tuple[float, float, float]
    colours: tuple[str, ...]
    wall_mounted: bool = False  # mirrors, paintings: hung on a wall, block nothing on the floor
    obstacle: bool = True  # rugs are seen but walked over


def _box(px, py, pz, sx, sy, sz) -> Part:
    return Part(BOX, (px, py, pz), (sx, sy, sz))


# Recipes. An object's frame has its origin on the floor at the footprint centre; L along x, D
# along y, H up. A box filling the footprint from the floor to height H is _box(0,0,.5,.5,.5,.5).
CATEGORIES: tuple[Category, ...] = (
    Category("sofa", (_box(0, 0, 0.25, 0.5, 0.5, 0.25), _box(0, -0.4, 0.6, 0.5, 0.1, 0.4)),
             (1.6, 0.8, 0.85), (2.2, 0.95, 0.95), ("red", "blue", "grey", "green", "brown")),
    Category("armchair", (_box(0, 0, 0.25, 0.5, 0.5, 0.25), _box(0, -0.4, 0.6, 0.5, 0.1, 0.4)),
             (0.75, 0.75, 0.9), (0.95, 0.9, 1.0), ("orange", "teal", "purple", "beige")),
    Category("bed", (_box(0, 0, 0.25, 0.5, 0.5, 0.25),
                     Part(ELLIPSOID, (0.38, 0, 0.55), (0.1, 0.35, 0.06))),
             (1.9, 1.4, 0.55), (2.1, 1.8, 0.6), ("white", "blue", "pink", "cream")),
    Category("table", (_box(0, 0, 0.95, 0.5, 0.5, 0.05), _box(0, 0, 0.45, 0.08, 0.08, 0.45)),
             (1.0, 0.8, 0.75), (1.4, 1.0, 0.8), ("brown", "white", "black")),
    Category("dining table", (_box(0, 0, 0.95, 0.5, 0.5, 0.05), _box(0, 0, 0.45, 0.1, 0.2, 0.45)),
             (1.6, 0.9, 0.75), (2.0, 1.1, 0.8), ("brown", "tan", "white")),
    Category("coffee table", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (0.9, 0.5, 0.4), (1.2, 0.6, 0.45), ("brown", "black", "tan")),
    Category("counter", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (1.6, 0.6, 0.9), (2.4, 0.7, 0.95), ("white", "grey", "beige", "black")),
    Category("fridge", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (0.7, 0.7, 1.7), (0.9, 0.8, 1.9), ("silver", "white", "black")),
    Category("stove", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (0.6, 0.6, 0.9), (0.8, 0.65, 0.95), ("black", "silver")),
    Category("sink", (_box(0, 0, 0.42, 0.5, 0.5, 0.42),
                      Part(ELLIPSOID, (0, 0, 0.86), (0.35, 0.35, 0.08))),
             (0.6, 0.5, 0.85), (0.8, 0.55, 0.9), ("white", "silver")),
    Category("toilet", (_box(0, -0.3, 0.5, 0.5, 0.2, 0.5),
                        Part(ELLIPSOID, (0, 0.15, 0.4), (0.45, 0.35, 0.4))),
             (0.45, 0.7, 0.8), (0.5, 0.75, 0.85), ("white",)),
    Category("bathtub", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (1.5, 0.7, 0.55), (1.7, 0.8, 0.6), ("white", "cream")),
    Category("mirror", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (0.7, 0.04, 0.9), (1.1, 0.05, 1.2), ("silver",), wall_mounted=True, obstacle=False),
    Category("painting", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (0.6, 0.04, 0.5), (1.0, 0.05, 0.8), ("red", "yellow", "blue", "green", "orange"),
             wall_mounted=True, obstacle=False),
    Category("plant", (Part(CAPSULE, (0, 0, 0.25), (0.15, 0.15, 0.17)),
                       Part(SPHERE, (0, 0, 0.7), (0.5, 0.5, 0.5))),
             (0.5, 0.5, 1.0), (0.8, 0.8, 1.4), ("green", "olive")),
    Category("lamp", (Part(CAPSULE, (0, 0, 0.42), (0.08, 0.08, 0.38)),
                      Part(SPHERE, (0, 0, 0.88), (0.5, 0.5, 0.5))),
             (0.35, 0.35, 1.5), (0.45, 0.45, 1.8), ("yellow", "white", "cream")),
    Category("bookshelf", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (0.9, 0.35, 1.7), (1.3, 0.4, 2.0), ("brown", "white", "black")),
    Category("desk", (_box(0, 0, 0.95, 0.5, 0.5, 0.05), _box(0.35, 0, 0.45, 0.15, 0.45, 0.45)),
             (1.2, 0.6, 0.75), (1.5, 0.75, 0.78), ("brown", "white", "grey")),
    Category("chair", (_box(0, 0, 0.25, 0.5, 0.5, 0.25), _box(0, -0.42, 0.55, 0.5, 0.08, 0.45)),
             (0.45, 0.45, 0.9), (0.55, 0.55, 1.0), ("black", "red", "blue", "brown")),
    Category("tv", (_box(0, 0, 0.2, 0.3, 0.5, 0.2), _box(0, -0.2, 0.7, 0.5, 0.05, 0.3)),
             (1.0, 0.4, 1.2), (1.4, 0.45, 1.4), ("black",)),
    Category("wardrobe", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (1.0, 0.6, 1.9), (1.6, 0.65, 2.2), ("brown", "white", "tan")),
    Category("dresser", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (0.9, 0.5, 0.8), (1.3, 0.55, 1.0), ("brown", "white", "cream")),
    Category("washing machine", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),
                                 Part(SPHERE, (0, 0.5, 0.55), (0.3, 0.3, 0.3))),
             (0.6, 0.6, 0.85), (0.65, 0.65, 0.9), ("white", "silver")),
    Category("cabinet", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (0.8, 0.45, 1.0), (1.2, 0.5, 1.4), ("white", "grey", "brown")),
    Category("rug", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (1.4, 1.0, 0.02), (2.2, 1.6, 0.02), ("red", "blue", "purple", "beige"),
             obstacle=False),
    Category("piano", (_box(0, 0, 0.5, 0.5, 0.5, 0.5),),
             (1.4, 0.6, 1.2), (1.6, 0.7, 1.3), ("black", "brown")),
    Category("treadmill", (_box(0, 0, 0.1, 0.5, 0.5, 0.1),
                           Part(CAPSULE, (0.42, 0, 0.6), (0.05, 0.05, 0.4))),
             (1.6, 0.7, 1.3), (1.9, 0.8, 1.4), ("black", "grey")),
    Category("exercise ball", (Part(SPHERE, (0, 0, 0.5), (0.5, 0.5, 0.5)),),
             (0.55, 0.55, 0.55), (0.7, 0.7, 0.7), ("blue", "red", "purple", "pink")),
    Category("vase", (Part(ELLIPSOID, (0, 0, 0.5), (0.5, 0.5, 0.5)),),
             (0.3, 0.3, 0.6), (0.4, 0.4, 0.9), ("blue", "white", "orange", "teal")),
)
CATEGORY_BY_NAME = {c.name: c for c in CATEGORIES}


@dataclasses.dataclass(frozen=True)
class RoomType:
    """A room type: wall and floor colour words and the furniture it holds."""

    name: str
    wall_colours: tuple[str, ...]
    floor_colour: str
    required: tuple[str, ...]  # placed first, always (if they fit)
    optional: tuple[str, ...]  # sampled to fill the room


ROOM_TYPES: tuple[RoomType, ...] = (
    RoomType("living room", ("beige", "cream"), "brown", ("sofa",),
             ("armchair", "coffee table", "tv", "plant", "lamp", "bookshelf", "rug", "painting",
              "piano")),
    RoomType("kitchen", ("yellow", "white"), "grey", ("counter", "fridge"),
             ("stove", "sink", "table", "chair", "plant", "cabinet")),
    RoomType("dining room", ("orange", "cream"), "tan", ("dining table",),
             ("chair", "cabinet", "painting", "plant", "lamp", "vase")),
    RoomType("bedroom", ("blue", "pink"), "beige", ("bed",),
             ("wardrobe", "dresser", "lamp", "mirror", "plant", "rug", "chair", "painting")),
    RoomType("bathroom", ("teal", "white"), "white", ("toilet", "sink"),
             ("bathtub", "mirror", "cabinet", "plant")),
    RoomType("office", ("grey", "green"), "navy", ("desk",),
             ("chair", "bookshelf", "lamp", "plant", "cabinet", "painting")),
    RoomType("hallway", ("white", "tan"), "brown", (),
             ("painting", "plant", "mirror", "vase", "cabinet", "rug")),
    RoomType("laundry room", ("silver", "white"), "grey", ("washing machine",),
             ("cabinet", "sink", "counter")),
    RoomType("gym", ("olive", "grey"), "black", ("treadmill",),
             ("exercise ball", "mirror", "bookshelf", "plant")),
)
ROOM_TYPE_BY_NAME = {r.name: r for r in ROOM_TYPES}

# Semantic classes for the per-pixel semantic image: 0 is the sky (no hit), then the structural
# classes, then one class per landmark category in catalogue order.
SEMANTIC_CLASSES: tuple[str, ...] = ("void", "wall", "floor", "door frame") + tuple(
    c.name for c in CATEGORIES
)
SEMANTIC_ID = {name: i for i, name in enumerate(SEMANTIC_CLASSES)}
