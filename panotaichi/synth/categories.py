"""The fixed label set of synthetic scenes (COCO panoptic categories), importable by any room.

Stuff (one segment per class): the room's shell and a rug. Things (one segment per instance):
the furniture. `CONFUSABLE` lists, per class, the classes a 2D model plausibly mistakes it for.
"""

from __future__ import annotations

from panotaichi.types import Category

CATEGORIES: tuple[Category, ...] = (
    Category(1, "wall", False, (174, 199, 232)),
    Category(2, "floor", False, (152, 223, 138)),
    Category(3, "ceiling", False, (219, 219, 141)),
    Category(4, "rug", False, (255, 187, 120)),
    Category(5, "table", True, (255, 127, 14)),
    Category(6, "chair", True, (214, 39, 40)),
    Category(7, "sofa", True, (148, 103, 189)),
    Category(8, "cabinet", True, (140, 86, 75)),
    Category(9, "box", True, (227, 119, 194)),
    Category(10, "lamp", True, (188, 189, 34)),
    Category(11, "bookshelf", True, (23, 190, 207)),
    Category(12, "tv", True, (44, 160, 44)),
    Category(13, "plant", True, (31, 119, 180)),
)

CATEGORY_BY_NAME: dict[str, Category] = {c.name: c for c in CATEGORIES}
CATEGORY_DICT: dict[int, Category] = {c.id: c for c in CATEGORIES}

# name -> names a 2D model confuses it with (stuff with stuff, things with things)
CONFUSABLE: dict[str, tuple[str, ...]] = {
    "wall": ("ceiling",),
    "floor": ("rug",),
    "ceiling": ("wall",),
    "rug": ("floor",),
    "table": ("cabinet", "chair"),
    "chair": ("sofa", "table"),
    "sofa": ("chair",),
    "cabinet": ("bookshelf", "table", "box"),
    "box": ("cabinet", "tv"),
    "lamp": ("plant",),
    "bookshelf": ("cabinet",),
    "tv": ("box",),
    "plant": ("lamp",),
}
