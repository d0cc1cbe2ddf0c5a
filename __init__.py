"""HiFi 3D: a Blender extension that turns captured data into high-fidelity 3D models.

Inside Blender this package is ``bl_ext.<repo>.hifi3d``; outside it is importable as ``hifi3d`` and
``hifi3d.core`` needs no Blender. Nothing here imports bpy at module level.
"""


def register():
    from . import addon, operators

    addon.register()
    operators.register()


def unregister():
    from . import addon, operators

    operators.unregister()
    addon.unregister()
