"""MJCF and terrain builders, installed as `gecode_warp.scenes`."""
