"""The neighbour list with a skin that relaxation uses (neighbours within R + skin, rebuilt only when a node has
moved more than skin/2 since the last build); it lives with the cell grid it is built on."""

from taichi_sph.core.grid import SkinList

__all__ = ["SkinList"]
