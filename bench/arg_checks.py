"""Argument checks shared by the benchmark scripts (bench/ is on each script's path)."""

from __future__ import annotations

import argparse


def require_at_least(parser: argparse.ArgumentParser, args: argparse.Namespace, **minimums: int) -> None:
  """A usage error naming the flag and its value for the first `args.<name>` below `minimums[name]`; a value of None
  (flag not given, its default chosen later) passes."""
  for name, least in minimums.items():
    value = getattr(args, name)
    if value is not None and value < least:
      parser.error(f"--{name.replace('_', '-')} must be at least {least}, got {value}")
