"""One module per user action; each exposes ``classes`` (registered in order)."""
import importlib

import bpy

# Pipelines register in this order; a module only appears here once its operator exists.
MODULES = ("views", "city", "fuse", "texture", "complete", "pipeline")


def _classes():
    for name in MODULES:
        yield from importlib.import_module(f".{name}", __name__).classes


def register():
    for cls in _classes():
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(list(_classes())):
        bpy.utils.unregister_class(cls)
