"""The matcher config file: TOML, a ``[matcher]`` table of MatcherConfig fields.

::

    # torquematch serve --matcher-config live.toml
    [matcher]
    threshold = 0.9          # fixed normalized-distance threshold (omit: calibrated on the index)
    hold_frames = 8
    calibration_warp = [0.8, 1.25]

Every key is a field of ``stream.matcher.MatcherConfig`` (docs/matching.md
lists them); an unknown key, a value of the wrong type or one out of range is
an error naming the file and the key. TOML has no null: a field whose default
is None is left out to keep it None. Read with the standard library's
``tomllib`` (Python >= 3.11) or ``tomli`` (its backport, a dependency on
Python 3.10 only).
"""

from __future__ import annotations

import dataclasses
import sys
import typing
from pathlib import Path
from typing import Any

from ..index.errors import ConfigFileError, MatcherError


def _toml() -> Any:
    if sys.version_info >= (3, 11):
        import tomllib

        return tomllib
    import tomli  # pyproject: a dependency on python < 3.11 only

    return tomli


def _accepts(hint: Any, value: Any) -> Any:
    """``value`` converted to the field type ``hint``, or raise TypeError."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        for a in args:
            if a is type(None):
                continue
            try:
                return _accepts(a, value)
            except TypeError:
                pass
        raise TypeError
    if origin is tuple:
        if not isinstance(value, list) or len(value) != len(args):
            raise TypeError
        return tuple(_accepts(a, v) for a, v in zip(args, value))
    if hint is bool:
        if not isinstance(value, bool):
            raise TypeError
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise TypeError
        return value
    raise TypeError


def matcher_config_from_dict(values: dict, base: Any = None, where: str = "matcher config") -> Any:
    """A MatcherConfig: ``base`` (default: the defaults) with ``values`` applied."""
    from .matcher import MatcherConfig

    base = base or MatcherConfig()
    hints = typing.get_type_hints(MatcherConfig)
    names = [f.name for f in dataclasses.fields(MatcherConfig)]
    changes = {}
    for key, value in values.items():
        if key not in names:
            close = [n for n in names if key.split("_")[0] in n][:4]
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ConfigFileError(f"{where}: unknown setting {key!r}{hint}")
        try:
            changes[key] = _accepts(hints[key], value)
        except TypeError:
            raise ConfigFileError(f"{where}: {key} = {value!r} is not a {hints[key]}") from None
    try:
        return dataclasses.replace(base, **changes)
    except MatcherError as exc:
        raise ConfigFileError(f"{where}: {exc}") from None


def load_matcher_config(path: str | Path, base: Any = None) -> Any:
    """The MatcherConfig of the TOML file at ``path`` (see the module doc)."""
    path = Path(path)
    toml = _toml()
    try:
        with open(path, "rb") as fh:
            data = toml.load(fh)
    except FileNotFoundError:
        raise ConfigFileError(f"{path}: matcher config file not found") from None
    except toml.TOMLDecodeError as exc:
        raise ConfigFileError(f"{path}: not valid TOML ({exc})") from None
    extra = sorted(k for k in data if k != "matcher")
    if extra:
        raise ConfigFileError(f"{path}: unknown table or key(s) {', '.join(extra)} (settings go under [matcher])")
    table = data.get("matcher", {})
    if not isinstance(table, dict):
        raise ConfigFileError(f"{path}: 'matcher' must be a table")
    return matcher_config_from_dict(table, base, where=str(path))
