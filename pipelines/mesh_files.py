"""Writing a :class:`analytics.surface.BoreMesh` as PLY, OBJ or GLB (``bore export --mesh``).

Written here with NumPy, not with Open3D's mesh writers, because those (Open3D 0.20, measured):
keep no extra vertex property (PLY, GLB: no ``deviation_um``); write OBJ coordinates with 6
significant digits (10 um lost at z = 5 m); and write a GLB that Open3D's own reader refuses
("Buffer view ... is out of range") once it has more than ~100,000 vertices. Open3D still writes
the point clouds (``pipelines.export``) and reads every file back in the tests.

=====  =========================================================================================
PLY    binary little-endian; vertex: double x y z (mm), uchar red green blue, float nx ny nz,
       float ``scalar_deviation_um`` (CloudCompare's scalar field ``deviation_um``: it loads a
       property as a scalar field only when its name contains "scal", and drops ``scalar_``) and
       the same values as ``quality`` (MeshLab's per-vertex quality; CloudCompare ignores it);
       face: ``list uchar int vertex_indices``
OBJ    text; ``v x y z r g b`` (mm, colours 0-1: the vertex-colour extension MeshLab, Blender
       and Open3D read; CloudCompare reads no vertex colours from an OBJ, in any version: its OBJ
       filter takes colours from materials only), ``vn``, ``f a//a b//b c//c``; OBJ has no
       per-vertex values
GLB    glTF 2.0 binary in **metres** (glTF's unit; y up in the bore and in glTF): POSITION,
       NORMAL, COLOR_0 (float RGB, **linear**, as glTF 2.0 requires: the map's sRGB colours through
       the sRGB transfer function, :func:`srgb_to_linear`), ``_DEVIATION_UM`` (a custom attribute:
       glTF names them with a leading underscore) and uint32 indices; float32 positions (glTF's
       only position type), i.e. 0.5 um resolution at 8 m. One material, unlit
       (``KHR_materials_unlit``, in ``extensionsUsed`` but not required: a viewer shows the
       vertex colours as they are, whatever its lights), with the fallback for viewers without
       the extension a white, non-metallic, fully rough ``pbrMetallicRoughness`` (lit, never
       black: glTF's default material is metallic 1, which shows black without an environment).
       Double-sided, so the bore is coloured from inside too. The mesh's ``extras`` name the units
       and the colour map
=====  =========================================================================================

``tests/test_export_viewers.py`` renders the GLB in three.js (headless Chromium) and compares the
pixels with ``RdBu_r``, and runs the Khronos glTF validator on it.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from analytics.surface import BoreMesh

COMMENT = "bore deviation surface: bore coordinates (mm), deviation_um signed (+ wear, - deposit), colours RdBu_r"


def _u8(rgb: np.ndarray) -> np.ndarray:
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


#: The deviation's vertex property (CloudCompare's scalar field ``deviation_um``).
PLY_VALUE = "scalar_deviation_um"


def write_ply(out: Path, mesh: BoreMesh, rgb: np.ndarray, range_um: float, name: str = "") -> None:
    v = np.zeros(mesh.n_vertices, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"),
                                         ("blue", "u1"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                                         (PLY_VALUE, "<f4"), ("quality", "<f4")])
    for k, axis in enumerate("xyz"):
        v[axis] = mesh.vertices_mm[:, k]
        v["n" + axis] = mesh.normals[:, k]
    c = _u8(rgb)
    v["red"], v["green"], v["blue"] = c[:, 0], c[:, 1], c[:, 2]
    v[PLY_VALUE] = v["quality"] = mesh.deviation_um
    f = np.zeros(mesh.triangles.shape[0], dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"], f["i"] = 3, mesh.triangles
    props = "".join(f"property {t} {n}\n" for t, n in [("double", "x"), ("double", "y"), ("double", "z"),
                                                        ("uchar", "red"), ("uchar", "green"), ("uchar", "blue"),
                                                        ("float", "nx"), ("float", "ny"), ("float", "nz"),
                                                        ("float", PLY_VALUE), ("float", "quality")])
    header = (f"ply\nformat binary_little_endian 1.0\ncomment {COMMENT} over +-{range_um:.1f} um\n"
              f"element vertex {mesh.n_vertices}\n{props}element face {f.size}\n"
              "property list uchar int vertex_indices\nend_header\n")
    with open(out, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())


def write_obj(out: Path, mesh: BoreMesh, rgb: np.ndarray, range_um: float, name: str = "") -> None:
    with open(out, "w", encoding="ascii") as fh:
        fh.write(f"# {COMMENT} over +-{range_um:.1f} um\n# {mesh.n_vertices} vertices, {len(mesh.triangles)} triangles\n")
        np.savetxt(fh, np.column_stack([mesh.vertices_mm, np.clip(rgb, 0, 1)]),
                   fmt="v %.6f %.6f %.6f %.4f %.4f %.4f")
        np.savetxt(fh, mesh.normals, fmt="vn %.6f %.6f %.6f")
        t = mesh.triangles.astype(np.int64) + 1
        np.savetxt(fh, np.repeat(t, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear, by the sRGB transfer function (IEC 61966-2-1)."""
    c = np.clip(np.asarray(c, dtype=float), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


#: The GLB's one material: unlit, with a lit fallback that shows the vertex colours (white base
#: colour, metallic 0, roughness 1) for viewers without KHR_materials_unlit.
UNLIT_MATERIAL = {"name": "deviation colours (unlit)", "doubleSided": True,
                  "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0,
                                           "roughnessFactor": 1.0},
                  "extensions": {"KHR_materials_unlit": {}}}


def write_glb(out: Path, mesh: BoreMesh, rgb: np.ndarray, range_um: float, name: str = "") -> None:
    """``name``: the node's and mesh's name (default: the file's stem)."""
    name = name or out.stem
    pos = (mesh.vertices_mm * 1e-3).astype("<f4")
    arrays = [("POSITION", pos, "VEC3"), ("NORMAL", mesh.normals.astype("<f4"), "VEC3"),
              ("COLOR_0", srgb_to_linear(rgb).astype("<f4"), "VEC3"),
              ("_DEVIATION_UM", mesh.deviation_um.astype("<f4"), "SCALAR")]
    blob, views, accessors, attributes = bytearray(), [], [], {}
    for name, a, kind in arrays:
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": a.nbytes, "target": 34962})
        acc = {"bufferView": len(views) - 1, "componentType": 5126, "count": int(a.shape[0]), "type": kind}
        if name == "POSITION":
            acc.update(min=[float(x) for x in pos.min(axis=0)], max=[float(x) for x in pos.max(axis=0)])
        attributes[name] = len(accessors)
        accessors.append(acc)
        blob += a.tobytes()
    idx = mesh.triangles.astype("<u4").ravel()
    views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": idx.nbytes, "target": 34963})
    accessors.append({"bufferView": len(views) - 1, "componentType": 5125, "count": int(idx.size), "type": "SCALAR"})
    blob += idx.tobytes()
    blob += b"\0" * (-len(blob) % 4)
    doc = {"asset": {"version": "2.0", "generator": "bore export"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"mesh": 0, "name": name}],
           "meshes": [{"name": name, "primitives": [{"attributes": attributes, "indices": len(accessors) - 1,
                                                         "material": 0, "mode": 4}],
                       "extras": {"units": "m (bore coordinates / 1000)", "deviation": "_DEVIATION_UM, um, + wear",
                                  "colour_map": f"RdBu_r over +-{range_um:.1f} um (COLOR_0 linear)"}}],
           "materials": [UNLIT_MATERIAL], "extensionsUsed": ["KHR_materials_unlit"],
           "buffers": [{"byteLength": len(blob)}], "bufferViews": views, "accessors": accessors}
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    with open(out, "wb") as fh:
        fh.write(struct.pack("<4sII", b"glTF", 2, total))
        fh.write(struct.pack("<I4s", len(js), b"JSON") + js)
        fh.write(struct.pack("<I4s", len(blob), b"BIN\0") + bytes(blob))


WRITERS = {"ply": write_ply, "obj": write_obj, "glb": write_glb}
