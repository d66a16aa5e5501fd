"""``bore export`` files opened in the tools a user opens them with, compared with the store:

- the GLB in three.js (npm ``three``, rendered in Debian's Chromium by ``playwright-core``): the pixels of
  known cells are ``RdBu_r`` of the stored deviation, unlit; without the unlit extension, the fallback
  material under an ambient light alone shows the same colours, not black. The Khronos glTF validator
  (npm ``gltf-validator``) finds no error and no warning.
- PLY points, PLY mesh and XYZ in Debian's CloudCompare (its command line, saving what it loaded as
  ASCII with a header): a scalar field named ``deviation_um`` holding the stored values; the OBJ's
  geometry (CloudCompare reads no OBJ vertex colours: docs/export.md says which formats keep them).

The tools are installed into ``.cache/`` on first use (``tests/tools.py``); each test skips, saying
why, when its tool cannot be had.
"""
from __future__ import annotations

import base64
import functools
import json
import os
import struct
import subprocess
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from pipelines import export as ex
from sensors.simulator import ScanConfig, default_foreign_body, save_run, simulate_run
from storage.store import Store
from tests.helpers import ingest_ok
from tests.tools import CHROMIUM_ARGS, chromium, cloudcompare, npm_modules

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


RUN = "L01-000300-a"
HERE = Path(__file__).resolve().parent / "viewers"
NPM = ("three@~0.187.0", "gltf-validator@2.0.0-dev.3.10", "playwright-core@^1.49.0")
UM = 1e-3  # mm


@pytest.fixture(scope="module")
def stored(tmp_path_factory, launcher):
    """One run with a foreign body (deviations far beyond the colour range) and an occluded sector."""
    scan = ScanConfig(n_frames=40, points_per_frame=800, occlusion_deg=7.0)
    sim = simulate_run(launcher, 300, np.random.default_rng(5), scan, foreign_body=default_foreign_body(launcher, scan))
    root = tmp_path_factory.mktemp("viewers")
    save_run(sim, root / "runs" / RUN)
    store = Store(root / "store")
    ingest_ok(root / "runs" / RUN, store, refresh=False)
    run = ex.load_stored_run(store, RUN)
    cells = store.query("SELECT frame, bin, z_mm, s_mm, deviation_um FROM deviation WHERE run_id = ? "
                        "ORDER BY frame, bin", [RUN]).to_pydict()
    return store, run, {k: np.asarray(v) for k, v in cells.items()}


def _rdbu_r_u8(dev, range_um):
    import matplotlib

    t = np.clip((np.asarray(dev, float) + range_um) / (2 * range_um), 0, 1)
    return np.round(matplotlib.colormaps["RdBu_r"](t)[..., :3] * 255)


def _without_unlit(glb: bytes) -> bytes:
    """The same GLB for a viewer that knows no KHR_materials_unlit: its lit fallback material."""
    n = struct.unpack("<I", glb[12:16])[0]
    doc = json.loads(glb[20:20 + n])
    for m in doc["materials"]:
        m.pop("extensions", None)
    doc.pop("extensionsUsed", None)
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    rest = glb[20 + n:]
    return struct.pack("<4sII", b"glTF", 2, 20 + len(js) + len(rest)) + struct.pack("<I4s", len(js), b"JSON") + js + rest


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


def _serve(folder: Path):
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(folder)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def _views(run, cells, range_um):
    """Orthographic views from outside the bore onto a few cells (the most worn, the most deposited, one
    near 0, five quantiles), each with the cells around it; only cells whose neighbours have nearly the
    same colour are checked (a pixel is within half a pixel of its vertex)."""
    pts, nrm = run.profile.point_at(cells["s_mm"])
    xyz_m = np.column_stack([pts, cells["z_mm"]]) * 1e-3
    colour = _rdbu_r_u8(cells["deviation_um"], range_um)
    key = {(int(f), int(b)): i for i, (f, b) in enumerate(zip(cells["frame"], cells["bin"]))}
    frames = sorted(set(cells["frame"].tolist()))
    nxt = dict(zip(frames, frames[1:]))
    prv = dict(zip(frames[1:], frames))

    def smooth(i):
        f, b = int(cells["frame"][i]), int(cells["bin"][i])
        nb = [key.get((g, c)) for g in (prv.get(f), f, nxt.get(f)) for c in (b - 1, b, b + 1)]
        nb = [j for j in nb if j is not None]   # all 8 neighbours there: the vertex is inside the surface
        return len(nb) == 9 and np.abs(colour[nb] - colour[i]).max() <= 30

    dev = cells["deviation_um"]
    ok = np.flatnonzero([smooth(i) for i in range(len(dev))])
    by = ok[np.argsort(dev[ok])]
    picks = [by[-1], by[0], ok[np.argmin(np.abs(dev[ok]))]] + [by[int(q * len(by))] for q in (0.1, 0.25, 0.5, 0.75, 0.9)]
    views, checked = [], []
    for i in picks:
        near = [int(j) for j in np.flatnonzero(np.linalg.norm(xyz_m - xyz_m[i], axis=1) < 7e-3) if j == i or smooth(j)]
        near.remove(int(i))
        near = [int(i)] + near                      # the target first
        eye = xyz_m[i] + 0.05 * np.r_[nrm[i], 0.0]
        views.append({"eye": eye.tolist(), "target": xyz_m[i].tolist(), "up": [0, 0, 1], "half_width": 0.008,
                      "width": 480, "height": 480, "points": xyz_m[near].tolist()})
        checked.append(np.asarray(near, int))
    return views, checked, colour


def _srgb_to_linear(c):
    c = np.asarray(c, float) / 255
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_glb_in_three_js_shows_rdbu_r_and_passes_the_gltf_validator(stored, tmp_path):
    exe = chromium()
    modules = npm_modules(*NPM)
    store, run, cells = stored
    dev = cells["deviation_um"]
    wear_range = float(np.percentile(np.abs(dev[dev > -1000]), 99))   # the bore's, not the foreign body's
    e = ex.export_run(store, RUN, tmp_path / "site" / "bore.glb", mesh="glb", range_um=wear_range)
    site = tmp_path / "site"
    (site / "fallback.glb").write_bytes(_without_unlit(e.path.read_bytes()))
    (site / "index.html").write_text((HERE / "glb_page.html").read_text())
    os.symlink(modules / "three", site / "three")
    views, checked, colour = _views(run, cells, e.range_um)
    server = _serve(site)
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/"
        spec = {"modules": str(modules), "chromium": exe, "args": CHROMIUM_ARGS, "url": url + "index.html",
                "validate": [str(e.path)],
                "views": [dict(v, glb=url + "bore.glb", ambient=None) for v in views] +
                         [dict(v, glb=url + "fallback.glb", ambient=1.0) for v in views]}
        (tmp_path / "spec.json").write_text(json.dumps(spec))
        r = subprocess.run(["node", str(HERE / "render_glb.cjs"), str(tmp_path / "spec.json")], capture_output=True,
                           text=True, timeout=600)
    finally:
        server.shutdown()
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout)
    issues = got["validation"][str(e.path)]["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]
    unlit, lit = got["views"][:len(views)], got["views"][len(views):]
    for k, view in enumerate(unlit):
        (tmp_path / f"unlit-{k}.png").write_bytes(base64.b64decode(view["info"]["png"].split(",", 1)[1]))
        (tmp_path / f"lit-{k}.png").write_bytes(base64.b64decode(lit[k]["info"]["png"].split(",", 1)[1]))
    assert unlit[0]["info"]["material"] == "MeshBasicMaterial" and unlit[0]["info"]["vertexColors"]
    assert lit[0]["info"]["material"] == "MeshStandardMaterial"
    n_checked, worst = 0, 0.0
    shown, wanted = [], []
    for k, idx in enumerate(checked):
        px = unlit[k]["pixels"]
        vis = np.array([p["visible"] for p in px], bool)
        assert vis[0] and vis.sum() >= 0.5 * len(px), f"view {k}: {vis.sum()} of {len(px)} cells visible"
        rgb = np.array([p["rgb"] for p in px], float)[vis]
        want = colour[idx[vis]]
        worst = max(worst, float(np.abs(rgb - want).max()))
        n_checked += int(vis.sum())
        shown.append(np.array([p["rgb"] for p in lit[k]["pixels"]], float)[vis])
        wanted.append(want)
    assert n_checked >= 40
    assert worst <= 4, f"unlit: pixels differ from RdBu_r by up to {worst:.0f}/255"
    # every target seen; the most worn is deep red (where sRGB values read as linear showed magenta),
    # the foreign body RdBu_r's darkest blue (clipped)
    assert all(v["pixels"][0]["visible"] for v in unlit)
    worn = np.array(unlit[0]["pixels"][0]["rgb"])
    assert worn[0] >= 100 and worn[0] > 3 * worn[2] and worn[1] < 40, worn   # deep red (RdBu_r's end: 103, 0, 31)
    assert np.abs(np.array(unlit[1]["pixels"][0]["rgb"]) - [5, 48, 97]).max() <= 2
    # the lit fallback under an ambient light alone: the same colours, dimmed by one factor, never black
    shown, wanted = _srgb_to_linear(np.concatenate(shown)), _srgb_to_linear(np.concatenate(wanted))
    k = float((shown * wanted).sum() / (wanted * wanted).sum())
    assert k > 0.25, f"lit fallback: {k:.2f} of the colour (black is 0)"
    assert np.abs(shown - k * wanted).max() < 0.03, "lit fallback: not the map's colours, dimmed"
    print(f"GLB: {n_checked} cells, worst {worst:.0f}/255 unlit; lit fallback at {k:.2f}; "
          f"three.js r{unlit[0]['info']['revision']}, validator {got['validation'][str(e.path)]['version']}")


def _cloudcompare(exe: str, src: Path, mesh: bool, tmp: Path):
    """``src`` opened by CloudCompare's command line and saved as ASCII with a header: (names, values)."""
    work = tmp / f"cc-{src.name}"
    work.mkdir()
    (work / src.name).symlink_to(src)
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", HOME=str(work), XDG_CONFIG_HOME=str(work))
    cmd = [exe, "-SILENT", "-NO_TIMESTAMP", "-O", src.name] + (["-EXTRACT_VERTICES"] if mesh else []) + \
        ["-C_EXPORT_FMT", "ASC", "-PREC", "8", "-ADD_HEADER", "-SAVE_CLOUDS"]
    r = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=300)
    out = sorted(work.glob("*.asc"))
    assert r.returncode == 0 and len(out) == 1, f"{' '.join(cmd)}: {r.stdout[-1500:]} {r.stderr[-1500:]}"
    header = out[0].read_text().splitlines()[0]
    assert header.startswith("//")
    return header[2:].split(" "), np.loadtxt(out[0], comments="//", ndmin=2)


def test_cloudcompare_loads_deviation_um_as_a_scalar_field(stored, tmp_path):
    exe = cloudcompare()
    store, run, cells = stored
    dev_store = cells["deviation_um"].astype(np.float32)
    # mesh PLY: one vertex per stored cell, in the store's order, deviation_um its value
    m = ex.export_run(store, RUN, tmp_path / "surface.ply", mesh="ply")
    names, v = _cloudcompare(exe, m.path, True, tmp_path)
    assert names[:7] == ["X", "Y", "Z", "R", "G", "B", "deviation_um"], names
    assert len(v) == len(dev_store)
    pts, _ = run.profile.point_at(cells["s_mm"])
    assert np.abs(v[:, :3] - np.column_stack([pts, cells["z_mm"]])).max() < 1 * UM   # float32 in CloudCompare
    np.testing.assert_allclose(v[:, 6], dev_store, rtol=0, atol=1e-3)
    assert np.abs(v[:, 3:6] - _rdbu_r_u8(dev_store, m.range_um)).max() <= 4
    # points PLY and XYZ: each point its cell's stored value (none for a point of an empty cell)
    known = np.unique(dev_store.astype(float))

    def off_store(vals):  # how far each value is from the nearest stored cell value
        i = np.clip(np.searchsorted(known, vals), 1, len(known) - 1)
        return np.minimum(np.abs(vals - known[i - 1]), np.abs(vals - known[i]))

    for fmt, tol in (("ply", 1e-6), ("xyz", 1e-3)):   # PLY: float32 as stored; XYZ: text of 3 decimals
        p = ex.export_run(store, RUN, tmp_path / f"points.{fmt}", points=fmt)
        names, v = _cloudcompare(exe, p.path, False, tmp_path)
        assert names == ["X", "Y", "Z", "R", "G", "B", "deviation_um"], (fmt, names)
        assert len(v) == p.n_items, fmt
        vals = v[:, 6]
        assert np.isnan(vals).sum() == p.n_no_value > 0, fmt       # the occluded sector's points
        fin = vals[np.isfinite(vals)]
        assert off_store(fin).max() <= tol * np.maximum(1.0, np.abs(fin)).max(), fmt
        assert np.isfinite(vals).sum() > 0.9 * len(vals)
    # OBJ: the geometry; its vertex colours CloudCompare does not read (docs/export.md)
    o = ex.export_run(store, RUN, tmp_path / "surface.obj", mesh="obj")
    names, v = _cloudcompare(exe, o.path, True, tmp_path)
    assert names[:3] == ["X", "Y", "Z"] and "R" not in names, \
        f"CloudCompare now reads OBJ vertex colours ({names}): say so in docs/export.md"
    assert len(v) >= 0.95 * len(dev_store)
