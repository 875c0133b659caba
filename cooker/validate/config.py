"""What a validation run checks and what fails it: `ValidateConfig`, read from a file and flags.

Why its own module: the config is the one input CI authors write by hand, so its errors are
usage errors (`ConfigError`, exit 2) with a message naming the key, never findings.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from runtime.files import read_regular

from ..findings import CODES, Severity
from ..gltf_io import Limits

CONFIG_KEYS = frozenset({"ignore", "fail_on", "limits", "cook", "max_locations"})
MAX_CONFIG_BYTES = 1 << 20
"""A config is a few lines written by hand; a larger file (or a device) is refused unread."""


class ConfigError(ValueError):
    """A bad --config file or option value: a usage error (exit 2), not a finding."""


@dataclass(frozen=True)
class ValidateConfig:
    fail_on: Severity = Severity.ERROR
    """Lowest severity that fails a file (and the run)."""
    ignore: frozenset[str] = frozenset()
    """Codes whose findings are dropped."""
    limits: Limits = field(default_factory=Limits)
    """The cooker's size limits, as the cook would apply them."""
    cook: bool = True
    """Run the full cook in memory when no error was found (catches late-stage refusals)."""
    max_locations: int = 5
    """Locations kept per aggregated finding."""


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Parse a JSON or TOML config file (by suffix; .toml is TOML, anything else JSON)."""
    path = Path(path)
    try:
        text = read_regular(path, MAX_CONFIG_BYTES)
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror or exc}") from None
    try:
        if path.suffix.lower() == ".toml":
            try:
                import tomllib  # optional: the standard library has it from Python 3.11
            except ImportError:
                raise ConfigError("TOML configs need Python 3.11 (tomllib); use JSON") from None
            data = tomllib.loads(text.decode("utf-8"))
        else:
            data = json.loads(text.decode("utf-8"))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"config {path} does not parse: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config {path} must be an object/table")
    unknown = set(data) - CONFIG_KEYS
    if unknown:
        raise ConfigError(f"config {path}: unknown keys {sorted(unknown)} "
                          f"(allowed: {sorted(CONFIG_KEYS)})")
    return data


def parse_size(text: str | int) -> int:
    """A byte count as the CLI and configs write it: 4294967296, 4G, 4GiB, 512M, 64k (binary
    units). Raises `ValueError` for anything else or a size below 1 MiB (nothing can be cooked
    in less, and a typo like `--max-memory 4` must not read as four bytes)."""
    if isinstance(text, int) and not isinstance(text, bool):
        value = text
    else:
        match = _SIZE.fullmatch(str(text).strip())
        if match is None:
            raise ValueError(f"{text!r} is not a size (e.g. 4G, 512M, 1073741824)")
        value = int(match[1]) << _UNIT_SHIFT[(match[2] or "").lower()[:1]]
    if value < 1 << 20:
        raise ValueError(f"{text!r} is below the smallest budget, 1M")
    return value


_SIZE = re.compile(r"(\d{1,15})\s*([kKmMgGtT](?:i?[bB])?|[bB])?")
_UNIT_SHIFT = {"": 0, "b": 0, "k": 10, "m": 20, "g": 30, "t": 40}


def make_config(file_values: dict[str, Any] | None = None, *, fail_on: str | None = None,
                ignore: tuple[str, ...] = (), max_elements: int | None = None,
                max_memory: int | None = None) -> ValidateConfig:
    """Config file values, then command-line values on top (CLI wins; ignore lists add up)."""
    v = dict(file_values or {})
    try:
        sev = Severity.parse(fail_on or v.get("fail_on", "error"))
    except (ValueError, AttributeError) as exc:
        raise ConfigError(str(exc)) from None
    if sev == Severity.INFO:
        raise ConfigError("fail_on must be error or warning")
    codes = list(v.get("ignore", []))
    if not all(isinstance(c, str) for c in codes):
        raise ConfigError("ignore must be a list of code strings")
    codes += list(ignore)
    unknown = [c for c in codes if c not in CODES]
    if unknown:
        raise ConfigError(f"unknown codes in ignore: {unknown} (see docs/VALIDATION.md)")
    limits = _limits(v.get("limits", {}))
    if max_elements is not None:
        limits = replace(limits, max_accessor_elements=max_elements)
    if max_memory is not None:
        limits = replace(limits, max_memory=max_memory)
    cook = v.get("cook", True)
    max_loc = v.get("max_locations", 5)
    if not isinstance(cook, bool) or not isinstance(max_loc, int) or max_loc < 0:
        raise ConfigError("cook must be a boolean and max_locations an integer >= 0")
    return ValidateConfig(fail_on=sev, ignore=frozenset(codes), limits=limits, cook=cook,
                          max_locations=max_loc)


def _limits(values: object) -> Limits:
    names = {f.name for f in fields(Limits)}
    if isinstance(values, dict) and isinstance(values.get("max_memory"), str):
        try:  # the budget may be written as the CLI writes it: "4G"
            values = {**values, "max_memory": parse_size(values["max_memory"])}
        except ValueError as exc:
            raise ConfigError(f"limits.max_memory: {exc}") from None
    if not isinstance(values, dict) or set(values) - names or not all(
            isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in values.values()):
        raise ConfigError(f"limits must map {sorted(names)} to integers >= 1")
    return replace(Limits(), **values)
