"""Test set-up: everything runs on the Warp CPU device, quietly."""

import warp as wp

wp.config.quiet = True
