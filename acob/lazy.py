"""Package faces that import on first use: ``from acob import Learner`` without ``import acob`` pulling in jax.

A package's ``__init__`` names, per submodule, the names it exports; ``lazy_face`` returns the
module ``__getattr__`` and ``__dir__`` (PEP 562) and ``__all__``. A name is imported from its
submodule the first time it is read, then kept on the package. Light submodules (``acob.atomic``)
so stay light to import, and a package face cannot create an import cycle.
"""

from __future__ import annotations

import importlib
import sys

__all__ = ["lazy_face"]


def lazy_face(package: str, exports: dict[str, tuple[str, ...]]):
    """-> (__getattr__, __dir__, __all__) for ``package``; ``exports`` maps submodule -> its exported names."""
    owner: dict[str, str] = {}
    for module, names in exports.items():
        for name in names:
            if name in owner:
                raise ValueError(f"{package}: {name!r} is exported by both {owner[name]} and {module}")
            owner[name] = module

    def __getattr__(name: str):
        if name not in owner:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{owner[name]}"), name)
        setattr(sys.modules[package], name, value)  # later reads skip __getattr__
        return value

    def __dir__():
        return sorted(set(vars(sys.modules[package])) | set(owner))

    return __getattr__, __dir__, sorted(owner)
