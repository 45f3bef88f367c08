"""The forward pass as compiled loops (numba): triangles binned to pixels (raster.py), the direct integrator's
shading (fused.py), the path tracer (path_fused.py), and a chunk's bookkeeping (grouping.py)."""
