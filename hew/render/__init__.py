"""Rendering: the differentiable raster ops (``ops``), the renderers that own their buffers
(``renderer``), shading (``shading``) and cameras (``cameras``).
"""

from hew.render.ops import (
    RenderInputError,
    antialias,
    coverage,
    edge_wings,
    interpolate,
    rasterize,
    texture,
)
from hew.render.renderer import (
    Renderer,
    TorchRenderer,
)
from hew.render.shading import (
    composite,
    lambertian,
    normal_image,
    random_light_directions,
    raster_normals,
    shade,
    vertex_normals,
)

__all__ = [
    "RenderInputError",
    "Renderer",
    "TorchRenderer",
    "antialias",
    "composite",
    "coverage",
    "edge_wings",
    "interpolate",
    "lambertian",
    "normal_image",
    "random_light_directions",
    "raster_normals",
    "rasterize",
    "shade",
    "texture",
    "vertex_normals",
]
