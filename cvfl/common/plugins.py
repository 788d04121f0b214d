"""Load a user's object by import path: ``package.module:name`` or ``path/to/file.py:name``."""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path
from typing import Any

from cvfl.common.errors import ConfigError


def import_object(path: str, key: str) -> Any:
    """Return the object ``path`` names; ``key`` (e.g. ``run.task``) words the errors.

    A target ending in ``.py`` is loaded from that file (relative to the working
    directory), so an example needs no installation; anything else is imported
    as a module from ``sys.path``.
    """
    target, _, attribute = path.rpartition(":")
    if not target or not attribute.isidentifier():
        raise ConfigError(f"{key} = {path!r}: expected 'module:name' or 'path/to/file.py:name'")
    try:
        module = _load_file(Path(target), key) if target.endswith(".py") else importlib.import_module(target)
        return getattr(module, attribute)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"{key} = {path!r} cannot be imported: {exc}") from None


def _load_file(file: Path, key: str):
    if not file.is_file():
        raise ConfigError(f"{key}: no file {str(file)!r}")
    name = "cvfl_plugin_" + hashlib.sha1(str(file.resolve()).encode()).hexdigest()[:12]
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, file)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and pickling look the module up by name
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module
