"""Enable the HiFi 3D extension from this source tree inside a bpy process (tests, tools, demo).

A temporary extension repository whose folder holds a ``hifi3d`` link to the repository root gives
the real ``bl_ext.<repo>.hifi3d`` module name, so ``__package__``, preferences and
``extension_path_user`` behave as in an installed extension. Call :func:`isolate_user_resources`
before ``import bpy`` so nothing touches the user's Blender configuration.
"""
import atexit
import os
import pathlib
import shutil
import tempfile

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


def isolate_user_resources() -> None:
    """Point Blender's user folders at a temporary directory (must run before ``import bpy``)."""
    if "BLENDER_USER_RESOURCES" not in os.environ:
        folder = tempfile.mkdtemp(prefix="hifi3d-blender-user-")
        os.environ["BLENDER_USER_RESOURCES"] = folder
        atexit.register(shutil.rmtree, folder, ignore_errors=True)


def _remove_link_folder(link: pathlib.Path) -> None:
    """Unlink first, so that removing the folder can never reach the repository behind the link."""
    link.unlink(missing_ok=True)
    shutil.rmtree(link.parent, ignore_errors=True)


def enable_extension(repo_module: str = "hifi3d_dev"):
    """Enable the extension from this tree; returns ``(module, module_name, disable)``."""
    import addon_utils
    import bpy

    src_parent = pathlib.Path(tempfile.mkdtemp(prefix="hifi3d-src-"))
    link = src_parent / "hifi3d"
    link.symlink_to(REPO_ROOT)
    atexit.register(_remove_link_folder, link)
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
