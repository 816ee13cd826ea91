"""Lazy re-exports for a package ``__init__`` (PEP 562), shared by
``torquematch.index`` and ``torquematch.stream``.

The package loads nothing on import (``torquematch --help`` and a user's
``import torquematch.index.errors`` stay fast); a public name's module is
imported on its first use and the value cached in the package's globals.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_exports(
    package: str, exports: dict[str, str], namespace: dict[str, Any]
) -> tuple[list[str], Callable[[str], Any], Callable[[], list[str]]]:
    """``(__all__, __getattr__, __dir__)`` for ``package``.

    exports : public name -> the module defining it, relative to ``package``
        (``"store"`` or ``"..index.errors"``)
    namespace : the package's ``globals()``, where looked-up names are cached
    """

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        relative = module if module.startswith(".") else f".{module}"
        value = getattr(importlib.import_module(relative, package), name)
        namespace[name] = value  # cache: the next lookup does not come here
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return sorted(exports), __getattr__, __dir__
