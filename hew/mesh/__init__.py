"""Meshes: validation and repair (``validate``), files in and out (``io``: OBJ/MTL/PNG, GLB) and
quality measures (``quality``: self-intersections, triangle quality), point queries
(``query``: closest surface points).
"""
