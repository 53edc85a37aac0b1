"""pytest plugin: make optional dependencies fail to import, as on a machine that lacks them.

``LITEVGGT_BLOCK_IMPORTS=open3d,scipy PYTHONPATH=tests python -m pytest -p import_blocker ...`` runs the
suite as if those modules (and their submodules) were installed but could not be loaded: importing one
raises a plain ``ImportError`` (not ModuleNotFoundError), like open3d does without the system's
libusb-1.0.so.0. Every test that needs a blocked module must then skip with the reason, never error
(tests/test_optional_imports.py checks this). Not a test module (no ``test_`` prefix).
"""

from __future__ import annotations

import importlib.abc
import os
import sys

BLOCKED = tuple(m for m in os.environ.get("LITEVGGT_BLOCK_IMPORTS", "").replace(" ", "").split(",") if m)


class BlockedImport(importlib.abc.MetaPathFinder):
    def __init__(self, names):
        self.names = tuple(names)

    def find_spec(self, fullname, path=None, target=None):
        if any(fullname == n or fullname.startswith(n + ".") for n in self.names):
            raise ImportError(f"{fullname.split('.')[0]}: libblocked.so.0: cannot open shared object file "
                              "(simulated by tests/import_blocker.py)")
        return None


if BLOCKED:
    for _name in list(sys.modules):
        if any(_name == n or _name.startswith(n + ".") for n in BLOCKED):
            del sys.modules[_name]
    sys.meta_path.insert(0, BlockedImport(BLOCKED))
