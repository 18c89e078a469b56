"""Run by a Python that has Blender's ``bpy`` (not by pytest): import a GLB with Blender's own glTF
importer and print what Blender made of it as one JSON line prefixed ``BLENDER_JSON``.

    python-with-bpy tests/blender_import_glb.py face_animated.glb
"""

import json
import sys

import bpy


def main(glb: str) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.import_scene.gltf(filepath=glb)
    meshes = []
    for ob in bpy.data.objects:
        if ob.type != "MESH":
            continue
        me = ob.data
        keys = [k.name for k in me.shape_keys.key_blocks] if me.shape_keys else []
        images = [n.image.name for m in me.materials if m and m.use_nodes
                  for n in m.node_tree.nodes if n.type == "TEX_IMAGE" and n.image]
        meshes.append({"name": ob.name, "polygons": len(me.polygons), "uv_layers": len(me.uv_layers),
                       "shape_keys": keys, "images": images})
    actions = [{"name": a.name, "frames": list(a.frame_range)} for a in bpy.data.actions]
    print("BLENDER_JSON" + json.dumps({"result": sorted(result), "version": bpy.app.version_string,
                                        "meshes": meshes, "actions": actions,
                                        "images": [list(i.size) for i in bpy.data.images]}))


main(sys.argv[-1])
