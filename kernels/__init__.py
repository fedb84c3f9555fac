"""Warp kernels of gecode_warp, installed as `gecode_warp.kernels`."""
