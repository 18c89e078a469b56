"""station animate outputs: a valid glTF 2.0 binary with texture, morph targets and animation, renders,
an APNG of the dynamics, a complete summary; clear errors for bad input.

The GLB is also checked by the Khronos glTF-Validator and loaded by three.js GLTFLoader (what web
viewers use) in node, when ``node`` and the npm packages are installed under .venv/node (.ci/setup
does that); without them those two tests are skipped."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from pipeline.anim.animate import animate_model
from pipeline.gltf import accessor_array, read_glb
from station.cli import main
from tests.test_anim_fixtures import save_test_model

NODE_MODULES = Path(__file__).resolve().parents[1] / ".venv" / "node" / "node_modules"
# a Python with Blender's bpy module (bash .ci/setup makes one when it can); FACESCAN_BLENDER_PYTHON overrides
BLENDER_PYTHON = Path(os.environ.get("FACESCAN_BLENDER_PYTHON",
                                     Path(__file__).resolve().parents[1] / ".venv" / "blender" / "bin" / "python"))

VALIDATE_JS = """
const fs = require('fs');
const v = require(process.argv[1] + '/gltf-validator');
v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])), {maxIssues: 200, writeTimestamp: false})
  .then((r) => console.log(JSON.stringify(r)), (e) => { console.error(String(e)); process.exit(1); });
"""

# node has no image decoder: createImageBitmap is replaced by a stand-in that reads the PNG size (IHDR)
THREE_JS = """
import { readFileSync } from 'node:fs';
import { pathToFileURL } from 'node:url';
const [modules, file] = process.argv.slice(2);
globalThis.self = globalThis;
globalThis.createImageBitmap = async (blob) => {
  const b = new DataView(await blob.arrayBuffer());
  return { width: b.getUint32(16), height: b.getUint32(20), close() {} };
};
const { GLTFLoader } = await import(pathToFileURL(modules + '/three/examples/jsm/loaders/GLTFLoader.js').href);
const data = readFileSync(file);
new GLTFLoader().parse(data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength), '', (gltf) => {
  const meshes = [];
  gltf.scene.traverse((o) => {
    if (!o.isMesh) return;
    const g = o.geometry;
    const map = o.material.map;
    meshes.push({ vertices: g.attributes.position.count, triangles: g.index.count / 3,
      morph_targets: (g.morphAttributes.position || []).length,
      target_names: Object.keys(o.morphTargetDictionary || {}),
      texture: map && map.image ? [map.image.width, map.image.height] : null,
      world_scale: o.getWorldScale(o.position.clone()).toArray() });
  });
  const animations = gltf.animations.map((a) => ({ name: a.name, duration: a.duration,
    tracks: a.tracks.map((t) => ({ name: t.name, keys: t.times.length, values: t.values.length })) }));
  console.log(JSON.stringify({ meshes, animations }));
}, (err) => { console.error(String(err)); process.exit(1); });
"""


def _node(package: str) -> str:
    node = shutil.which("node")
    if node is None or not (NODE_MODULES / package).is_dir():
        pytest.skip(f"node or the npm package {package} is not installed (bash .ci/setup installs it)")
    return node


def khronos_validate(glb: Path) -> dict[str, Any]:
    """The Khronos glTF-Validator's report (dict) on ``glb``; skips the test without node/validator."""
    node = _node("gltf-validator")
    out = subprocess.run([node, "-e", VALIDATE_JS, str(NODE_MODULES), str(glb)], capture_output=True,
                         text=True, timeout=60, check=True)
    report: dict[str, Any] = json.loads(out.stdout)
    return report


def three_js_load(glb: Path, tmp: Path) -> dict[str, Any]:
    """What three.js GLTFLoader makes of ``glb`` (meshes, morph targets, texture, animations)."""
    node = _node("three")
    script = tmp / "three_load.mjs"
    script.write_text(THREE_JS)
    out = subprocess.run([node, str(script), str(NODE_MODULES), str(glb)], capture_output=True, text=True,
                         timeout=60, check=True)
    loaded: dict[str, Any] = json.loads(out.stdout)
    return loaded


def blender_import(glb: Path) -> dict[str, Any]:
    """What Blender's own glTF importer makes of ``glb``; skips the test without a bpy Python."""
    if not BLENDER_PYTHON.exists():
        pytest.skip(f"no Python with Blender's bpy at {BLENDER_PYTHON} (bash .ci/setup makes one when it can)")
    out = subprocess.run([str(BLENDER_PYTHON), str(Path(__file__).with_name("blender_import_glb.py")), str(glb)],
                         capture_output=True, text=True, timeout=300, check=True)
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("BLENDER_JSON"))
    loaded: dict[str, Any] = json.loads(line[len("BLENDER_JSON"):])
    return loaded


def assert_valid_gltf(report: dict[str, Any]) -> None:
    """No error, warning, info or hint from the validator (each one is listed in the message)."""
    issues = report["issues"]
    listed = [f"{m['code']} ({m['severity']}) {m.get('pointer', '')}: {m['message']}" for m in issues["messages"]]
    assert issues["numErrors"] == issues["numWarnings"] == issues["numInfos"] == issues["numHints"] == 0, \
        "\n".join(listed)


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    root = tmp_path_factory.mktemp("anim")
    save_test_model(root / "model", 1200)
    tl = root / "timeline.json"
    tl.write_text(json.dumps({"keyframes": [{"time_s": 0.0}, {"time_s": 0.2, "aus": {"12": 1.0, "6": 0.5}},
                                            {"time_s": 0.4, "aus": {"26": 1.0}}]}))
    summary = animate_model(root / "model", root / "out", ("happiness", "surprise"), timeline=tl, max_steps=60)
    return root, summary


@pytest.mark.slow
def test_glb_is_valid_gltf2_with_texture_targets_and_animation(result: tuple[Path, dict[str, object]]) -> None:
    root, _ = result
    doc, binchunk = read_glb((root / "out" / "face_animated.glb").read_bytes())
    assert doc["asset"]["version"] == "2.0"
    assert doc["nodes"][0]["scale"] == [0.001, 0.001, 0.001]
    prim = doc["meshes"][0]["primitives"][0]
    pos = accessor_array(doc, binchunk, prim["attributes"]["POSITION"])
    acc = doc["accessors"][prim["attributes"]["POSITION"]]
    assert np.allclose(pos.min(0), acc["min"]) and np.allclose(pos.max(0), acc["max"])
    idx = accessor_array(doc, binchunk, prim["indices"])
    assert idx.max() < len(pos) and len(idx) % 3 == 0
    for view in doc["bufferViews"]:
        assert view["byteOffset"] % 4 == 0 and view["byteOffset"] + view["byteLength"] <= len(binchunk)
        if "byteStride" in view:
            assert view["byteStride"] % 4 == 0 and 4 <= view["byteStride"] <= 252
    names = doc["meshes"][0]["extras"]["targetNames"]
    assert names[:2] == ["happiness", "surprise"]
    assert len(prim["targets"]) == len(names) == len(doc["meshes"][0]["weights"])
    model_v = np.array([[float(c) for c in ln.split()[1:4]] for ln in
                        (root / "model" / "face.obj").read_text().splitlines() if ln.startswith("v ")])
    # the model's vertices first, then the lip cut's lower copies and the mouth bag (pipeline.anim.mouth)
    assert len(pos) > len(model_v) and np.allclose(pos[: len(model_v)], model_v, atol=1e-3)
    deltas = [accessor_array(doc, binchunk, t["POSITION"]) for t in prim["targets"][:2]]
    for d, t in zip(deltas, prim["targets"][:2], strict=True):
        a = doc["accessors"][t["POSITION"]]
        assert np.allclose(d.min(0), a["min"]) and np.allclose(d.max(0), a["max"])
        assert 1.0 < np.abs(d).max() < 40.0               # the expression moved the face, sanely
    anim = doc["animations"][0]
    inp = doc["accessors"][anim["samplers"][0]["input"]]
    out = doc["accessors"][anim["samplers"][0]["output"]]
    assert out["count"] == inp["count"] * len(names)
    assert anim["channels"][0]["target"] == {"node": 0, "path": "weights"}
    # an independent glTF reader (trimesh) loads it too
    import trimesh

    scene = trimesh.load(root / "out" / "face_animated.glb")
    geo = next(iter(scene.geometry.values()))
    assert len(geo.faces) == len(idx) // 3
    img = doc["images"][0]
    view = doc["bufferViews"][img["bufferView"]]
    png = binchunk[view["byteOffset"]: view["byteOffset"] + view["byteLength"]]
    assert cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR) is not None


@pytest.mark.slow
def test_glb_passes_the_khronos_validator(result: tuple[Path, dict[str, object]]) -> None:
    root, _ = result
    report = khronos_validate(root / "out" / "face_animated.glb")
    assert_valid_gltf(report)
    info = report["info"]
    assert info["version"] == "2.0" and info["animationCount"] == 1 and info["materialCount"] == 1
    assert info["hasMorphTargets"] and info["hasTextures"]


@pytest.mark.slow
def test_glb_loads_in_three_js(result: tuple[Path, dict[str, object]], tmp_path: Path) -> None:
    root, summary = result
    doc, _ = read_glb((root / "out" / "face_animated.glb").read_bytes())
    got = three_js_load(root / "out" / "face_animated.glb", tmp_path)
    (mesh,) = got["meshes"]
    prim = doc["meshes"][0]["primitives"][0]
    assert mesh["vertices"] == doc["accessors"][prim["attributes"]["POSITION"]]["count"]
    assert mesh["target_names"] == doc["meshes"][0]["extras"]["targetNames"]
    assert mesh["morph_targets"] == len(prim["targets"]) and mesh["texture"] is not None
    assert mesh["world_scale"] == pytest.approx([0.001] * 3)
    (anim,) = got["animations"]
    (track,) = anim["tracks"]
    assert track["name"].endswith(".morphTargetInfluences")
    assert track["values"] == track["keys"] * mesh["morph_targets"]
    assert anim["duration"] == pytest.approx(summary["timeline"]["duration_s"], abs=0.05)  # type: ignore[index]


@pytest.mark.slow
def test_glb_imports_in_blender(result: tuple[Path, dict[str, object]]) -> None:
    root, summary = result
    doc, _ = read_glb((root / "out" / "face_animated.glb").read_bytes())
    got = blender_import(root / "out" / "face_animated.glb")
    assert got["result"] == ["FINISHED"]
    (mesh,) = got["meshes"]
    prim = doc["meshes"][0]["primitives"][0]
    assert mesh["polygons"] == doc["accessors"][prim["indices"]]["count"] // 3
    assert mesh["uv_layers"] == 1 and len(mesh["images"]) == 1
    # Blender turns every morph target into a shape key, after its "Basis"
    assert mesh["shape_keys"] == ["Basis", *doc["meshes"][0]["extras"]["targetNames"]]
    (action,) = got["actions"]
    fps = 24.0   # Blender's default scene rate, at which the importer keys the timeline
    assert action["frames"][1] / fps == pytest.approx(summary["timeline"]["duration_s"], abs=0.1)  # type: ignore[index]


@pytest.mark.slow
def test_renders_and_apng(result: tuple[Path, dict[str, object]]) -> None:
    root, summary = result
    out = root / "out"
    for name in ("neutral", "happiness", "surprise"):
        img = cv2.imread(str(out / f"expression_{name}.png"))
        assert img is not None and img.shape[1] == 2 * img.shape[0]
        assert (img < 250).mean() > 0.1                     # the face is in the picture
    neutral = cv2.imread(str(out / "expression_neutral.png")).astype(int)
    happy = cv2.imread(str(out / "expression_happiness.png")).astype(int)
    assert np.abs(neutral - happy).mean() > 0.05
    data = (out / "dynamics.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    off, kinds, frames = 8, [], 0
    while off < len(data):
        (n,) = struct.unpack(">I", data[off:off + 4])
        kind = data[off + 4:off + 8]
        crc = struct.unpack(">I", data[off + 8 + n:off + 12 + n])[0]
        assert crc == zlib.crc32(data[off + 4:off + 8 + n]) & 0xFFFFFFFF
        kinds.append(kind)
        frames += kind == b"fcTL"
        off += 12 + n
    assert kinds[1] == b"acTL" and kinds[-1] == b"IEND" and frames > 5
    assert (out / "animation.json").is_file() and summary["files"]


@pytest.mark.slow
def test_decimated_simulation_drives_the_full_mesh(tmp_path: Path) -> None:
    """`station animate --sim-elements N`: the physics runs on about N triangles and the glb still
    carries every input vertex, each morph target moving the face."""
    save_test_model(tmp_path / "m", 1200)
    assert main(["animate", str(tmp_path / "m"), "--expression", "happiness", "--out", str(tmp_path / "o"),
                 "--sim-elements", "500", "--no-render"]) == 0
    s = json.loads((tmp_path / "o" / "animation.json").read_text())
    assert abs(s["tissue_elements"] - 500) <= 25 < s["render_mesh"]["triangles"] - 500
    doc, binchunk = read_glb((tmp_path / "o" / "face_animated.glb").read_bytes())
    prim = doc["meshes"][0]["primitives"][0]
    assert doc["accessors"][prim["attributes"]["POSITION"]]["count"] == s["render_mesh"]["vertices"]
    d = np.linalg.norm(accessor_array(doc, binchunk, prim["targets"][0]["POSITION"]), axis=1)
    assert 1.0 < d.max() < 20.0


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["animate", str(tmp_path / "nope"), "--expression", "happiness", "--out", str(tmp_path / "o")]) == 2
    assert "missing face.obj" in capsys.readouterr().err
    save_test_model(tmp_path / "m", 600)
    bad = tmp_path / "t.json"
    bad.write_text('{"keyframes": [{"time_s": 0, "aus": {"12": 3}}]}')
    assert main(["animate", str(tmp_path / "m"), "--timeline", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "outside 0..1" in capsys.readouterr().err
    assert not (tmp_path / "o" / "animation.json").exists()
