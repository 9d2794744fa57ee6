"""taichi_sph: meshless (SPH) point clouds and their operators, on Taichi.

Importing the package never initialises Taichi: call :func:`taichi_sph.runtime.init` first.
"""

__version__ = "0.1.0"
