"""Imports a model into an empty Blender scene, as a user does, and prints what Blender
made of it as one JSON line after "import-result ".

    blender -b --factory-startup --python tests/tools/blender-import.py -- MODEL

MODEL is a .glb (Blender's glTF importer) or an .obj (its OBJ importer, y-up). Both turn
the file's y-up frame into Blender's z-up one.
"""

import json
import sys

import bpy
import numpy
from mathutils import Vector

# Debian's Blender 3.4 glTF importer still uses `numpy.bool`, which the NumPy it runs with
# (1.24) no longer has; the alias is what NumPy itself defined it as.
if not hasattr(numpy, "bool"):
    numpy.bool = bool

path = sys.argv[sys.argv.index("--") + 1]
bpy.ops.wm.read_factory_settings(use_empty=True)
if path.endswith(".glb"):
    bpy.ops.import_scene.gltf(filepath=path)
else:
    bpy.ops.wm.obj_import(filepath=path, forward_axis="NEGATIVE_Z", up_axis="Y")

meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
result = {"objects": len(meshes)}
if meshes:
    obj = meshes[0]
    corners = [obj.matrix_world @ Vector(c) for c in obj.bound_box]
    mesh = obj.data
    images = []
    for slot in obj.material_slots:
        material = slot.material
        if material and material.use_nodes:
            images += [
                n.image.name
                for n in material.node_tree.nodes
                if n.type == "TEX_IMAGE" and n.image is not None and n.image.size[0] > 0
            ]
    result.update(
        {
            "min": [min(c[i] for c in corners) for i in range(3)],
            "max": [max(c[i] for c in corners) for i in range(3)],
            "faces": len(mesh.polygons),
            "uv_maps": len(mesh.uv_layers),
            "materials": len(obj.material_slots),
            "images": images,
            "smooth_faces": sum(1 for p in mesh.polygons if p.use_smooth),
            "custom_normals": mesh.has_custom_normals,
        }
    )
print("import-result " + json.dumps(result))
