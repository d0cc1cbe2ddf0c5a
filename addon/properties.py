"""Scene settings users see in the HiFi 3D panel: ``scene.hifi3d.<pipeline>.<setting>``.

One PropertyGroup per pipeline, all under ``HIFI3D_PG_settings`` (``bpy.types.Scene.hifi3d``).
Operators copy these into their own properties in ``invoke()``; script calls pass keywords.
A 0 in a count (Resolution, Iterations) leaves the choice to the core, which tunes it to the views.
"""
import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

SOURCE_ITEMS = (
    ('SCENE', "Scene Cameras", "Render depth and classes from the scene's cameras first"),
    ('FOLDER', "Views Folder", "A views folder (views.json) written by Render Views or another tool"),
    ('COLMAP', "COLMAP Workspace", "A COLMAP dense workspace (sparse/ and stereo/depth_maps/)"),
)


class HIFI3D_PG_views(bpy.types.PropertyGroup):
    folder: StringProperty(name="Views Folder", subtype='DIR_PATH',
                           description="Where Render Views writes, and Import Views reads, a views folder")
    selected_only: BoolProperty(name="Selected Cameras Only", default=False,
                                description="Render only the selected cameras instead of every camera")


class HIFI3D_PG_fusion(bpy.types.PropertyGroup):
    source: EnumProperty(name="Source", items=SOURCE_ITEMS, default='SCENE',
                         description="Where the depth maps and cameras come from")
    folder: StringProperty(name="Folder", subtype='DIR_PATH',
                           description="Views folder or COLMAP workspace to fuse (Source 'Views Folder' or 'COLMAP')")
    discretisation: EnumProperty(name="Discretisation", default='auto',
                                 description="How the volume is divided into unknowns", items=(
        ('auto', "Auto", "Adaptive Band where the voxel grid would hold more cells than the measured crossover of "
                         "their times, Voxel Grid otherwise and wherever the band cannot run (the default)"),
        ('band', "Adaptive Band", "Voxel grid on cells twice as large, then the finest cells solved only in the "
                                  "band where a surface can be (far fewer unknowns at fine cell sizes)"),
        ('fem', "Adaptive FEM", "P1 finite elements on an adaptive tetrahedral mesh (slightly more accurate "
                                "class borders, but several times slower than the grid unless most of the "
                                "volume is far from surfaces)"),
        ('grid', "Voxel Grid", "Regular voxel grid with finite differences (fastest on small scenes)")))
    max_elements: IntProperty(name="Element Budget", default=400_000, min=1000,
                              description="Upper bound on tetrahedra / voxels (memory and time grow with it)")
    iterations: IntProperty(name="Iterations", default=0, min=0,
                            description="Primal-dual iteration cap (0 = automatic)")
    resolution: IntProperty(name="Resolution", default=0, min=0,
                            description="Number of finest cells the scene's bounding box is divided into, which sets "
                                        "the cell size (0 = automatic: about 300,000, but no finer than the depth "
                                        "maps resolve)")
    cell_size: FloatProperty(name="Cell Size", default=0.0, min=0.0, subtype='DISTANCE', precision=4,
                             description="Size of the finest cells; overrides Resolution (0 = set by Resolution)")
    prior_model: EnumProperty(name="Class Priors", default='metric',
                              description="How the surface cost between two classes is modelled", items=(
        ('metric', "Metric", "Jump fields per class pair (fast); priors that break the triangle inequality "
                             "act as their cheapest chain of pairs"),
        ('non_metric', "Non-Metric", "Edge couplings: every class pair pays its own cost (about 4x the memory)")))
    labels: EnumProperty(name="Labels", default='views', description="Where each face's class comes from", items=(
        ('views', "From Views", "The class maps of the views that see the face (depth-tested), with the "
                                "volume's label as a prior"),
        ('volume', "Volume", "The volumetric solve's label alone")))
    decimation: FloatProperty(name="Keep Faces", default=1.0, min=0.01, max=1.0, subtype='FACTOR',
                              description="Share of the faces kept by a label-preserving decimation (1 = none)")
    tiles: EnumProperty(name="Tiles", default='AUTO', description="Whether the volume is solved in tiles of one "
                        "lattice, welded into one mesh (memory per tile instead of for the whole scene)", items=(
        ('AUTO', "Auto", "Tiles only when the single solve would not fit in memory"),
        ('OFF', "Off", "One solve (refused with the cell size that fits when it does not)"),
        ('GRID', "N x M", "Tiles X x Tiles Y tiles")))
    tiles_x: IntProperty(name="Tiles X", default=2, min=1, max=64, description="Tiles along x (Tiles 'N x M')")
    tiles_y: IntProperty(name="Tiles Y", default=2, min=1, max=64, description="Tiles along y (Tiles 'N x M')")
    workers: IntProperty(name="Workers", default=0, min=0, max=256,
                         description="Worker processes of a local Dask cluster that solve the tiles (needs dask and "
                                     "distributed; 0 = one tile after another in Blender's own process)")


class HIFI3D_PG_completion(bpy.types.PropertyGroup):
    also_mesh: BoolProperty(name="Also Mesh the Result", default=False,
                            description="Create a second object: a screened Poisson mesh of the completed cloud")


class HIFI3D_PG_texture(bpy.types.PropertyGroup):
    source: EnumProperty(name="Source", default='SCENE', description="Where the calibrated photos come from", items=(
        ('SCENE', "Scene Cameras", "Cameras that carry a background image"),
        ('FOLDER', "Views Folder", "A views folder whose views have an image")))
    folder: StringProperty(name="Folder", subtype='DIR_PATH',
                           description="Views folder (or COLMAP workspace) with the photos (Source 'Views Folder')")
    size: EnumProperty(name="Texture Size", default='AUTO',
                       description="Width and height of the new texture, in texels", items=(
        ('AUTO', "Auto", "The largest size at or below x4 the photos' own resolution on the mesh"),
        ('1024', "1K", "1024 x 1024 texels"), ('2048', "2K", "2048 x 2048 texels"),
        ('4096', "4K", "4096 x 4096 texels"), ('8192', "8K", "8192 x 8192 texels"),
        ('CUSTOM', "Custom", "The size set in Custom Size")))
    custom_size: IntProperty(name="Custom Size", default=1536, min=16, max=8192,
                             description="Texture width and height in texels, when Texture Size is Custom")
    blur: EnumProperty(name="Camera Blur", default='AUTO', description="How much the camera blurs each photo pixel",
                       items=(
        ('AUTO', "Auto", "Estimated from the photos (each view predicted from the others)"),
        ('BOX', "Box", "A sharp pixel: the pixel's area and nothing more"),
        ('GAUSSIAN', "Gaussian", "The pixel's area blurred by a Gaussian of Blur Sigma pixels"),
        ('BLACKMAN_HARRIS', "Blackman-Harris (Cycles default)",
         "Cycles' default pixel filter: a Blackman-Harris window of filter width 1.5 pixels")))
    blur_sigma: FloatProperty(name="Blur Sigma", default=0.5, min=0.0, max=2.0, precision=2,
                              description="Width of the camera's Gaussian blur in photo pixels (Camera Blur Gaussian)")
    method: EnumProperty(name="Method", default='learned', description="How the photos are combined into the texture",
                         items=(
        ('learned', "Learned", "Multi-view aggregation with a learned single-image prior"),
        ('variational', "Variational", "Multi-view super-resolution with a total-variation prior"),
        ('blend', "Blend", "Weighted average of the photos (no super-resolution)")))


class HIFI3D_PG_settings(bpy.types.PropertyGroup):
    views: PointerProperty(type=HIFI3D_PG_views)
    fusion: PointerProperty(type=HIFI3D_PG_fusion)
    completion: PointerProperty(type=HIFI3D_PG_completion)
    texture: PointerProperty(type=HIFI3D_PG_texture)


def copy_unset(operator, group, names) -> None:
    """Copy the panel's ``group`` settings ``names`` into the operator's properties the caller did not set."""
    for name in names:
        if not operator.properties.is_property_set(name):
            setattr(operator, name, getattr(group, name))


_classes = (HIFI3D_PG_views, HIFI3D_PG_fusion, HIFI3D_PG_completion, HIFI3D_PG_texture, HIFI3D_PG_settings)
_register, _unregister = bpy.utils.register_classes_factory(_classes)


def register():
    _register()
    bpy.types.Scene.hifi3d = PointerProperty(type=HIFI3D_PG_settings)


def unregister():
    del bpy.types.Scene.hifi3d
    _unregister()
