"""The synthetic house world: procedural floor plans, a ray-cast renderer and grounded instructions,
written in the real connectivity / R2R / image-store formats (see :mod:`.world`)."""
from .layout import House, generate_house
from .render import RenderConfig
from .world import (
    SPLITS,
    WorldConfig,
    WorldInfo,
    build_house,
    ensure_world,
    export_hdf5_views,
    generate_world,
    house_records,
    load_world,
)

__all__ = [
    "SPLITS",
    "House",
    "RenderConfig",
    "WorldConfig",
    "WorldInfo",
    "build_house",
    "ensure_world",
    "export_hdf5_views",
    "generate_house",
    "generate_world",
    "house_records",
    "load_world",
]
