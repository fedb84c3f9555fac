"""Test set-up: everything runs on the Warp CPU device, without Warp's per-module log lines."""

import warp as wp

wp.config.log_level = wp.LOG_WARNING
