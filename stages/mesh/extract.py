"""Marching cubes for the mesh stage: the shared sparse, chunked extractor (stages/common/marching.py)."""
from stages.common.marching import bounded, grid_nodes, sparse_marching_cubes, weld

__all__ = ["bounded", "grid_nodes", "sparse_marching_cubes", "weld"]
