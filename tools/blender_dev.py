"""Enable the HiFi 3D extension from this source tree inside a bpy process (tests, tools, demo).

A temporary extension repository whose folder holds a ``hifi3d`` link to the repository root gives
the real ``bl_ext.<repo>.hifi3d`` module name, so ``__package__``, preferences and
``extension_path_user`` behave as in an installed extension. Call :func:`isolate_user_resources`
before ``import bpy`` so nothing touches the user's Blender configuration.
"""
import os
import pathlib
import tempfile

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


def isolate_user_resources() -> None:
    """Point Blender's user folders at a temporary directory (must run before ``import bpy``)."""
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="hifi3d-blender-user-"))


def enable_extension(repo_module: str = "hifi3d_dev"):
    """Enable the extension from this tree; returns ``(module, module_name, disable)``."""
    import addon_utils
    import bpy

    src_parent = pathlib.Path(tempfile.mkdtemp(prefix="hifi3d-src-"))
    (src_parent / "hifi3d").symlink_to(REPO_ROOT)
    repos = bpy.context.preferences.extensions.repos
    repo = repos.new(name=f"HiFi3D {repo_module}", module=repo_module, custom_directory=str(src_parent),
                     source='USER')
    name = f"bl_ext.{repo_module}.hifi3d"
    mod = addon_utils.enable(name, default_set=True, handle_error=None)
    if mod is None:
        raise RuntimeError(f"the HiFi 3D extension failed to enable as {name}")

    def disable():
        addon_utils.disable(name, default_set=True)
        repos.remove(repo)

    return mod, name, disable
