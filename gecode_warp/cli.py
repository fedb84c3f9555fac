"""An argparse CLI generated from (nested) config dataclasses: one flag per field.

A nested dataclass field `ppo` of `TrainConfig` gives flags `--ppo.clip` etc.; every flag's help
text is the field's `help` metadata and its default (unless the help words its default itself).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from pathlib import Path
from typing import Any, Literal


def field_type(tp):
  """(python type for argparse, choices or None) of a field annotation; `X | None` gives X's."""
  origin = typing.get_origin(tp)
  if origin in (typing.Union, types.UnionType):
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    return field_type(args[0])
  if origin is Literal:
    choices = typing.get_args(tp)
    return type(choices[0]), choices
  return tp, None


def _add_fields(parser: argparse.ArgumentParser, cls, prefix: str, defaults: bool = True) -> None:
  """One flag per (nested) field of `cls`; without `defaults`, a flag not given leaves no attribute."""
  hints = typing.get_type_hints(cls)
  for f in dataclasses.fields(cls):
    tp = hints[f.name]
    if dataclasses.is_dataclass(tp):
      _add_fields(parser, tp, f"{prefix}{f.name}.", defaults)
      continue
    base, choices = field_type(tp)
    default = f.default if f.default is not dataclasses.MISSING else None
    if not defaults:
      default = argparse.SUPPRESS
    flag = "--" + (prefix + f.name).replace("_", "-")
    help_text = f.metadata.get("help", "")
    if "(default:" not in help_text:  # a help text that words its default itself keeps it
      help_text += f" (default: {default})"
    if base is bool:
      parser.add_argument(
        flag, dest=prefix + f.name, action=argparse.BooleanOptionalAction, default=default, help=help_text
      )
    else:
      parser.add_argument(flag, dest=prefix + f.name, type=base, choices=choices, default=default, help=help_text)


def make_dir(path: Path, flag: str) -> Path:
  """Create the directory `path` (and its parents) for the option `flag`; a ValueError (a usage error) names both
  if it cannot be made, e.g. because a file is there."""
  try:
    path.mkdir(parents=True, exist_ok=True)
  except OSError as e:
    raise ValueError(f"{flag} {path} cannot be made a directory ({type(e).__name__}: {e})") from e
  return path


class _Parser(argparse.ArgumentParser):
  """An ArgumentParser whose usage errors are the message and a pointer to --help, not the whole usage block."""

  def error(self, message: str):
    self.exit(2, f"{self.prog}: error: {message}\n(`{self.prog} --help` lists every flag)\n")


def _join_negative_values(argv: list[str]) -> list[str]:
  """`--flag -1e-4` as `--flag=-1e-4`: argparse takes a value starting with "-" as a flag unless it is a plain
  negative integer or decimal, so a negative number in scientific notation would be "expected one argument"."""
  out: list[str] = []
  for token in argv:
    if out and out[-1].startswith("--") and "=" not in out[-1] and token.startswith("-") and _is_number(token):
      out[-1] = f"{out[-1]}={token}"
    else:
      out.append(token)
  return out


def _is_number(token: str) -> bool:
  try:
    float(token)
  except ValueError:
    return False
  return True


def _build(cls, values: dict[str, Any], prefix: str):
  hints = typing.get_type_hints(cls)
  kwargs = {}
  for f in dataclasses.fields(cls):
    if dataclasses.is_dataclass(hints[f.name]):
      kwargs[f.name] = _build(hints[f.name], values, f"{prefix}{f.name}.")
    else:
      kwargs[f.name] = values[prefix + f.name]
  return cls(**kwargs)


def parse_config(
  cls,
  argv: list[str] | None = None,
  description: str | None = None,
  finish=None,
  check_flags=None,
  prog: str | None = None,
):
  """Parse `argv` into an instance of the dataclass `cls`; a value its config rejects (ValueError) is a usage error.

  `check_flags(values, given)`, when passed, runs before the config is built (`values`: the parsed flags by dotted
  field name; `given`: the set of those whose flags appear in `argv`, e.g. {"task", "ppo.clip"}), so that a flag
  the command does not take is reported rather than a value the config then rejects. `finish(cfg, given)`, when
  passed, completes the parsed config and its result is returned. The ValueError or FileNotFoundError of either is a
  usage error too; a usage error prints its message and exits with status 2. `prog` names the command in the usage
  line. A negative number in scientific notation may follow its flag (`--ppo.policy-lr -1e-4`).
  """
  parser = _Parser(prog=prog, description=description or cls.__doc__)
  _add_fields(parser, cls, "")
  argv = _join_negative_values(sys.argv[1:] if argv is None else argv)
  try:
    values = vars(parser.parse_args(argv))
    flags = _Parser(add_help=False)
    _add_fields(flags, cls, "", defaults=False)
    given = set(vars(flags.parse_args(argv)))
    if check_flags is not None:
      check_flags(values, given)
    cfg = _build(cls, values, "")
    return cfg if finish is None else finish(cfg, given)
  except (ValueError, FileNotFoundError) as e:
    parser.error(str(e))
