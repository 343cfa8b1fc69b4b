"""Differentiable Gaussian splatting: the map container, the render entry and its backends."""
from .gaussians import GaussianMap
from .ply import PlyError, load_ply, save_ply
from .render import RenderOutput, render

__all__ = ["GaussianMap", "PlyError", "RenderOutput", "load_ply", "render", "save_ply"]
