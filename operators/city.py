"""Add Procedural City: the seeded city block of ``core.synth.city`` plus aerial cameras, as Blender data.

Each object carries its urban class in the ``hifi3d_class`` custom property and a material per
class, so Render Views can render class maps and the fusion benchmark can score them.
"""
import bpy
from bpy.props import EnumProperty, IntProperty

from ..addon import convert
from ..addon.jobs import JobOperator
from ..addon.materials import principled_material
from ..core.errors import InputError
from ..core.synth import city

# Linear RGB base colours per class (viewport and render).
CLASS_COLORS = {
    "ground": (0.18, 0.20, 0.12),
    "building": (0.62, 0.55, 0.45),
    "roof": (0.45, 0.12, 0.08),
    "vegetation": (0.05, 0.30, 0.06),
}
SKY_COLOR = (0.35, 0.45, 0.60)


def class_material(class_name: str):
    """The shared material of one class (reused when it already exists, so repeated cities share it)."""
    name = f"HiFi3D {class_name}"
    material = bpy.data.materials.get(name)
    if material is not None:
        return material
    material = principled_material(name, (*CLASS_COLORS[class_name], 1.0), roughness=0.8)
    material["hifi3d_class"] = class_name
    return material


def _sun():
    """A sun from the south-east, low enough that walls and roofs get different shading."""
    light = bpy.data.lights.new("HiFi3D Sun", 'SUN')
    light.energy = 4.0
    light.angle = 0.05
    sun = bpy.data.objects.new("HiFi3D Sun", light)
    sun.rotation_euler = (0.75, 0.0, 2.3)
    return sun


def _sky():
    """A plain sky colour for scenes without a world (photos would otherwise be black where the sun is not)."""
    world = bpy.data.worlds.new("HiFi3D Sky")
    world.color = SKY_COLOR
    background = world.node_tree.nodes.get("Background") if world.node_tree else None
    if background is not None:
        background.inputs["Color"].default_value = (*SKY_COLOR, 1.0)
        background.inputs["Strength"].default_value = 1.0
    return world


class HIFI3D_OT_add_procedural_city(JobOperator, bpy.types.Operator):
    """Add a seeded procedural city block (ground, buildings, roofs, trees, with classes) and aerial cameras"""
    bl_idname = "hifi3d.add_procedural_city"
    bl_label = "Add Procedural City"
    bl_options = {'REGISTER', 'UNDO'}
    job_label = "Add Procedural City"

    seed: IntProperty(name="Seed", default=0, min=0,
                      description="Random seed of the city and its cameras: the same seed gives the same scene")
    size: EnumProperty(name="Size", default='SMALL', description="How many building lots the block has", items=(
        ('SMALL', "Small", "2 x 2 lots: a smoke-test scene (4 views are enough)"),
        ('MEDIUM', "Medium", "3 x 3 lots (about 20 views)"),
        ('LARGE', "Large", "6 x 5 lots: a city block for about 60 views")))
    n_views: IntProperty(name="Views", default=8, min=0, max=500,
                         description="Aerial cameras to add (nadir and oblique); 0 adds none")
    width: IntProperty(name="Width", default=320, min=16, max=8192, description="Image width of the cameras, pixels")
    height: IntProperty(name="Height", default=240, min=16, max=8192, description="Image height of the cameras, pixels")

    def gather(self, context):
        if context.scene is None:
            raise InputError("Add Procedural City needs a scene to add the city to")
        return dict(seed=self.seed, size=self.size, n_views=self.n_views, width=self.width, height=self.height)

    @staticmethod
    def compute(inputs, progress):
        progress(0.0, "generating the city")
        block = city.generate_city(inputs["seed"], inputs["size"])
        progress(0.7, "placing cameras")
        cameras = (city.aerial_cameras(inputs["n_views"], inputs["width"], inputs["height"], block.focus_bounds,
                                       seed=inputs["seed"]) if inputs["n_views"] else [])
        progress(1.0, "done")
        return block, cameras

    def apply(self, context, result):
        block, cameras = result
        scene = context.scene
        name = f"HiFi3D City {self.size.title()} {self.seed}"
        collection = bpy.data.collections.new(name)
        collection["hifi3d_seed"] = self.seed
        for obj_name, mesh, class_name in block.objects:
            obj = convert.trimesh_to_object(obj_name, mesh, collection)
            obj["hifi3d_class"] = class_name
            obj.data.materials.append(class_material(class_name))
        if cameras:
            camera_collection = bpy.data.collections.new(f"{name} Cameras")
            collection.children.link(camera_collection)
            # Built for the render size set below, so the scene itself changes only at the end.
            camera_objects = [convert.camera_from_core(cam, f"city_camera_{i:02d}", camera_collection, scene,
                                                       frame=cameras[0]) for i, cam in enumerate(cameras)]
        collection.objects.link(_sun())
        # Last, once nothing can fail: the only changes to existing data.
        scene.collection.children.link(collection)
        if scene.world is None:
            scene.world = _sky()
        if cameras:
            convert.match_scene_to_camera(scene, cameras[0])
        if cameras and scene.camera is None:
            scene.camera = camera_objects[0]
        return f"Added '{collection.name}': {len(block.objects)} objects, {len(cameras)} cameras"


classes = (HIFI3D_OT_add_procedural_city,)
