"""Argument checks shared by the benchmark scripts (bench/ is on each script's path)."""

from __future__ import annotations

import argparse


def require_at_least(parser: argparse.ArgumentParser, args: argparse.Namespace, **minimums: int) -> None:
  """A usage error naming the flag and its value for the first `args.<name>` (or value of a list flag) below
  `minimums[name]`; a value of None (flag not given, its default chosen later) passes."""
  for name, least in minimums.items():
    value = getattr(args, name)
    for v in value if isinstance(value, list) else [value]:
      if v is not None and v < least:
        parser.error(f"--{name.replace('_', '-')} must be at least {least}, got {v}")


def require_minibatch_fits(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
  """A usage error when `args.minibatch` exceeds `args.batch` (PPOConfig's rule, checked before any env is built)."""
  if args.minibatch > args.batch:
    parser.error(f"--minibatch must be at most --batch ({args.batch}), got {args.minibatch}")
