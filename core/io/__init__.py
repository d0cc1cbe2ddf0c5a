"""File formats: the views folder, COLMAP workspaces, PLY/OBJ meshes and point clouds, images.

Readers validate everything and raise :class:`~..errors.InputError` naming the file and field;
they never modify their inputs. Writers are atomic (temporary file, then rename).
"""
from .atomic import atomic_write, write_json
from .colmap import find_colmap_workspace, read_colmap, write_colmap
from .images import linear_to_srgb, read_image, srgb_to_linear, write_texture_png
from .meshes import read_mesh
from .obj import read_obj, write_obj
from .ply import read_point_cloud, read_semantic_mesh, write_point_cloud, write_semantic_mesh
from .scene import read_scene
from .views_folder import read_views_folder, write_views_folder

__all__ = ["atomic_write", "write_json", "find_colmap_workspace", "read_colmap", "write_colmap",
           "linear_to_srgb", "read_image", "srgb_to_linear", "write_texture_png", "read_mesh", "read_obj",
           "write_obj", "read_point_cloud", "read_semantic_mesh", "write_point_cloud",
           "write_semantic_mesh", "read_scene", "read_views_folder", "write_views_folder"]
