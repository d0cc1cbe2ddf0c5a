"""The one Principled-BSDF material builder the operators share.

A result's material is a new Principled BSDF wired to the output: a flat base colour (class
materials), or shader nodes placed left of the BSDF that feed its Base Color (an attribute mix, an
image texture). Colours are linear RGBA, as Blender stores them.
"""
import bpy

_COLUMN = 220  # horizontal spacing of the nodes that feed the BSDF


def _bsdf(material):
    return next(n for n in material.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')


def principled_material(name: str, colour=None, roughness=None):
    """A new material whose Principled BSDF reaches the output; ``colour`` is also the viewport colour."""
    material = bpy.data.materials.new(name)
    nodes, links = material.node_tree.nodes, material.node_tree.links
    bsdf = next((n for n in nodes if n.type == 'BSDF_PRINCIPLED'), None) or nodes.new("ShaderNodeBsdfPrincipled")
    if not bsdf.outputs[0].links:
        out = next((n for n in nodes if n.type == 'OUTPUT_MATERIAL'), None) or nodes.new("ShaderNodeOutputMaterial")
        links.new(bsdf.outputs[0], out.inputs["Surface"])
    if colour is not None:
        material.diffuse_color = colour
        bsdf.inputs["Base Color"].default_value = colour
    if roughness is not None:
        bsdf.inputs["Roughness"].default_value = roughness
    return material


def add_input_node(material, node_type: str, column: int):
    """A new shader node ``column`` places left of the BSDF (1 = next to it)."""
    bsdf = _bsdf(material)
    node = material.node_tree.nodes.new(node_type)
    node.location = (bsdf.location.x - column * _COLUMN - 100, bsdf.location.y)
    return node


def link_base_colour(material, output) -> None:
    """Drive the BSDF's Base Color from a node ``output`` socket."""
    material.node_tree.links.new(output, _bsdf(material).inputs["Base Color"])
