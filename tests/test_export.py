"""``bore export``: the files read back with Open3D match the store (poses, deviation grid, colours)."""
from __future__ import annotations

import json
import shutil
import struct

import numpy as np
import pytest
from typer.testing import CliRunner

from analytics.deviation import ContourBins
from analytics.surface import deviation_rgb
from pipelines import export as ex
from pipelines.mesh_files import srgb_to_linear
from pipelines.cli import app
from sensors.runformat import read_run
from sensors.simulator import ScanConfig, default_foreign_body, save_run, simulate_run
from storage.store import Store
from tests.helpers import ingest_ok

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


o3d = pytest.importorskip("open3d")
RUN = "L01-000300-a"
UM = 1e-3  # mm


@pytest.fixture(scope="module")
def stored(tmp_path_factory, launcher):
    """One run with a foreign body (deviations of -5000 um next to tens of um), ingested."""
    scan = ScanConfig(n_frames=40, points_per_frame=800)
    sim = simulate_run(launcher, 300, np.random.default_rng(5), scan, foreign_body=default_foreign_body(launcher, scan))
    root = tmp_path_factory.mktemp("export")
    save_run(sim, root / "runs" / RUN)
    store = Store(root / "store")
    ingest_ok(root / "runs" / RUN, store, refresh=False)
    return store, root / "runs" / RUN, ex.load_stored_run(store, RUN)


def _truth_points(store, run_dir):
    """Independently of pipelines.export: the run's points placed with the stored poses."""
    run = read_run(run_dir)
    poses = store.query("SELECT frame, z_mm, roll_rad, tx_mm, ty_mm FROM poses WHERE run_id = ? AND roll_rad IS NOT NULL "
                        "ORDER BY frame", [RUN]).to_pydict()
    out = []
    for k, f in enumerate(run.frame):
        if f not in poses["frame"]:
            continue
        i = poses["frame"].index(f)
        xy = run.points.xy[k][run.points.mask[k]]
        c, s = np.cos(poses["roll_rad"][i]), np.sin(poses["roll_rad"][i])
        out.append(np.column_stack([c * xy[:, 0] - s * xy[:, 1] + poses["tx_mm"][i],
                                    s * xy[:, 0] + c * xy[:, 1] + poses["ty_mm"][i], np.full(len(xy), poses["z_mm"][i])]))
    return np.concatenate(out)


def _mpl_rgb(dev, range_um):
    import matplotlib

    return matplotlib.colormaps["RdBu_r"](np.clip((np.asarray(dev) + range_um) / (2 * range_um), 0, 1))[:, :3]


def test_points_ply_are_the_stored_poses_and_recover_the_stored_grid(stored, tmp_path):
    store, run_dir, run = stored
    e = ex.export_run(store, RUN, tmp_path / "p.ply", points="ply", deviation="point")
    pc = o3d.t.io.read_point_cloud(str(e.path))
    xyz = pc.point.positions.numpy()
    truth = _truth_points(store, run_dir)
    assert xyz.shape == truth.shape and e.n_items == len(truth)
    assert np.abs(xyz - truth).max() < 1 * UM
    dev = pc.point[ex.PLY_VALUE].numpy().ravel()
    # the median of the points' own deviations per (frame, bin) is the stored grid cell
    near = run.profile.closest(np.ascontiguousarray(xyz[:, :2]))
    bins = ContourBins.for_profile(run.profile, run.bin_mm).index(near.segment, near.s_mm)
    zu, zi = np.unique(np.round(xyz[:, 2], 6), return_inverse=True)
    key = zi * 10_000 + bins
    cells = store.query("SELECT z_mm, bin, deviation_um, n_points FROM deviation WHERE run_id = ?", [RUN]).to_pydict()
    ckey = np.searchsorted(zu, np.round(cells["z_mm"], 6)) * 10_000 + np.asarray(cells["bin"])
    # cells that dropped no glint (all their points count in n_points): the median of every point
    whole = [i for i, k in enumerate(ckey[:400]) if np.count_nonzero(key == k) == cells["n_points"][i]]
    assert len(whole) >= 0.9 * 400
    got = np.array([np.median(dev[key == ckey[i]]) for i in whole])
    assert np.abs(got - np.asarray(cells["deviation_um"])[whole]).max() < 0.05  # um (float32 points vs kernel)
    assert dev.min() < -4000 and np.abs(dev).min() < 50  # the foreign body and the worn bore, both there
    # colours: the stated map (matplotlib's RdBu_r) of the deviation, over the run's range
    rgb = pc.point.colors.numpy()
    assert rgb.dtype == np.uint8 and np.abs(rgb / 255.0 - _mpl_rgb(dev, e.range_um)).max() < 4 / 255
    assert e.range_um == pytest.approx(np.percentile(np.abs(cells["deviation_um"]), 99.5))


def test_points_by_cell_carry_the_stored_values_in_every_format(stored, tmp_path):
    store, run_dir, run = stored
    ply = ex.export_run(store, RUN, tmp_path / "c.ply", points="ply", range_um=100.0)
    pcd = ex.export_run(store, RUN, tmp_path / "c.pcd", points="pcd", range_um=100.0)
    xyz = ex.export_run(store, RUN, tmp_path / "c.xyz", points="xyz", range_um=100.0)
    a, b = o3d.t.io.read_point_cloud(str(ply.path)), o3d.t.io.read_point_cloud(str(pcd.path))
    text = np.loadtxt(xyz.path, delimiter=",", comments="//")
    pa, pb, pc = a.point.positions.numpy(), b.point.positions.numpy(), text[:, :3]
    assert len(pa) == len(pb) == len(pc) == ply.n_items
    assert np.abs(pa - pb).max() < 1 * UM and np.abs(pa - pc).max() < 1 * UM
    dev = a.point[ex.PLY_VALUE].numpy().ravel()
    stored_values = set(np.round(store.query("SELECT deviation_um FROM deviation WHERE run_id = ?", [RUN])
                                 .column(0).to_numpy(), 3))
    finite = dev[np.isfinite(dev)]
    assert set(np.round(finite, 3)) <= stored_values          # every value is a cell's stored value
    assert np.isnan(dev).sum() == ply.n_no_value
    np.testing.assert_array_equal(dev, b.point.deviation_um.numpy().ravel())
    np.testing.assert_allclose(text[:, 6], dev, atol=5e-4)
    assert open(xyz.path).readline() == "//X,Y,Z,R,G,B,deviation_um\n"
    want = np.round(deviation_rgb(dev, 100.0) * 255)
    assert np.abs(a.point.colors.numpy() - want).max() == 0 and np.abs(text[:, 3:6] - want).max() == 0
    grey = a.point.colors.numpy()[np.isnan(dev)]
    assert (grey == 128).all()
    # clipped beyond the range: the foreign body is the darkest blue
    assert np.allclose(a.point.colors.numpy()[dev < -1000], [5, 48, 97], atol=0)


def test_mesh_vertices_are_the_grid_cells_on_the_design_contour(stored, tmp_path):
    store, _, run = stored
    cells = store.query("SELECT frame, z_mm, bin, s_mm, deviation_um FROM deviation WHERE run_id = ? "
                        "ORDER BY frame, bin", [RUN]).to_pydict()
    e = ex.export_run(store, RUN, tmp_path / "m.ply", mesh="ply")
    m = o3d.io.read_triangle_mesh(str(e.path))
    v, t = np.asarray(m.vertices), np.asarray(m.triangles)
    pts, nrm = run.profile.point_at(np.asarray(cells["s_mm"]))
    assert len(v) == len(cells["frame"]) == e.n_items
    assert np.abs(v - np.column_stack([pts, cells["z_mm"]])).max() < 1 * UM
    values = o3d.t.io.read_point_cloud(str(e.path)).point[ex.PLY_VALUE].numpy().ravel()
    np.testing.assert_array_equal(values, np.asarray(cells["deviation_um"], np.float32))
    assert np.abs(np.asarray(m.vertex_colors) - _mpl_rgb(cells["deviation_um"], e.range_um)).max() < 4 / 255
    # triangles join neighbouring cells (next frame, next bin, around the closed contour), facing outward
    n_bins = ContourBins.for_profile(run.profile, run.bin_mm).n_bins
    frame_rank = {f: i for i, f in enumerate(sorted(set(cells["frame"])))}
    rank = np.array([frame_rank[f] for f in cells["frame"]])[t]
    b = np.asarray(cells["bin"])[t]
    assert len(t) > 1.5 * len(v) and (np.ptp(rank, axis=1) == 1).all()
    db = np.abs(b[:, :, None] - b[:, None, :]) % (n_bins - 1)
    assert (np.minimum(db, n_bins - db) <= 1).all()
    face_n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    assert (np.einsum("ij,ij->i", face_n[:, :2], nrm[t[:, 0]]) > 0).all()


def test_mesh_obj_and_glb_read_back(stored, tmp_path):
    store, _, run = stored
    surf = ex.stored_mesh(run)
    srgb = deviation_rgb(surf.deviation_um, run.range_um)
    for fmt, scale in (("obj", 1.0), ("glb", 1000.0)):
        rgb = srgb if fmt == "obj" else srgb_to_linear(srgb)   # glTF's COLOR_0 is linear
        e = ex.export_run(store, RUN, tmp_path / f"m.{fmt}", mesh=fmt)
        m = o3d.io.read_triangle_mesh(str(e.path))
        v, t = np.asarray(m.vertices) * scale, np.asarray(m.triangles)
        used = np.unique(surf.triangles).size    # Open3D's OBJ reader drops vertices of no triangle (lone cells)
        assert len(v) in (surf.n_vertices, used) and len(t) == len(surf.triangles), fmt
        # Open3D's readers may reorder vertices: compare triangle corners
        assert np.abs(v[t] - surf.vertices_mm[surf.triangles]).max() < 1 * UM, fmt
        assert np.abs(np.asarray(m.vertex_colors)[t] - rgb[surf.triangles]).max() < 1e-3, fmt
    blob = (tmp_path / "m.glb").read_bytes()
    n = struct.unpack("<I", blob[12:16])[0]
    doc = json.loads(blob[20:20 + n])
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["_DEVIATION_UM"]]
    view = doc["bufferViews"][acc["bufferView"]]
    data = np.frombuffer(blob[28 + n:], "<f4", count=acc["count"], offset=view["byteOffset"])
    np.testing.assert_array_equal(data, surf.deviation_um.astype(np.float32))
    # unlit, with a lit fallback that shows the vertex colours (not glTF's default metallic 1)
    assert doc["extensionsUsed"] == ["KHR_materials_unlit"] and "extensionsRequired" not in doc
    mat = doc["materials"][doc["meshes"][0]["primitives"][0]["material"]]
    assert "KHR_materials_unlit" in mat["extensions"]
    assert mat["pbrMetallicRoughness"] == {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0,
                                           "roughnessFactor": 1.0}


def test_srgb_to_linear_is_the_srgb_transfer_function():
    c = np.array([0.0, 0.04045, 0.5, 1.0, 103 / 255])
    want = [0.0, 0.04045 / 12.92, ((0.5 + 0.055) / 1.055) ** 2.4, 1.0, ((103 / 255 + 0.055) / 1.055) ** 2.4]
    np.testing.assert_allclose(srgb_to_linear(c), want, rtol=1e-12)
    assert srgb_to_linear(np.array([0.5]))[0] == pytest.approx(0.21404, abs=1e-5)   # the familiar mid-grey


def test_mesh_displaced_moves_vertices_along_the_normal(stored):
    _, _, run = stored
    flat, relief = ex.stored_mesh(run), ex.stored_mesh(run, displace=10.0)
    moved = np.linalg.norm(relief.vertices_mm - flat.vertices_mm, axis=1)
    np.testing.assert_allclose(moved, np.abs(flat.deviation_um) * 10.0 / 1000.0, atol=1e-9)


def test_bore_export_command(stored, tmp_path, monkeypatch):
    store, run_dir, _ = stored
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["export", RUN, "--store", str(store.root), "--mesh", "glb"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / f"{RUN}-surface.glb").exists() and str(tmp_path / f"{RUN}-surface.glb") in r.stdout
    r = CliRunner().invoke(app, ["export", RUN, "--store", str(store.root)])   # default: points as PLY
    assert r.exit_code == 0 and (tmp_path / f"{RUN}.ply").exists() and "points from" in r.stdout
    r = CliRunner().invoke(app, ["export", RUN, "--store", str(store.root), "--format", "pcd", "--out", "x.ply"])
    assert r.exit_code == 2 and "x.ply: expected a file ending in .pcd" in r.output
    r = CliRunner().invoke(app, ["export", "L09-000000-z", "--store", str(store.root), "--mesh", "ply"])
    assert r.exit_code == 2 and "is not in the store" in r.output


def test_exports_are_written_whole_or_not_at_all(stored, tmp_path, monkeypatch):
    store, _, _ = stored
    out = tmp_path / "m.ply"
    out.write_bytes(b"what was there")

    def broken(*a, **k):
        raise OSError("disk full")
    monkeypatch.setitem(ex.WRITERS, "ply", broken)
    with pytest.raises(OSError, match="disk full"):
        ex.export_run(store, RUN, out, mesh="ply")
    assert out.read_bytes() == b"what was there" and sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]


def test_export_points_need_the_run_folder(stored, tmp_path):
    store, run_dir, run = stored
    moved = tmp_path / "elsewhere"
    shutil.copytree(run_dir, moved)
    gone = ex.StoredRun(**{**run.__dict__, "source_path": str(tmp_path / "gone")})
    with pytest.raises(Exception, match="does not exist; name the run folder with --run-dir"):
        ex.registered_points(gone)
    assert len(ex.registered_points(gone, run_dir=moved).xyz_mm) > 0
    other = tmp_path / "other"
    shutil.copytree(run_dir, other)
    meta = json.loads((other / "run.json").read_text())
    meta["run_id"] = "L01-000300-b"
    (other / "run.json").write_text(json.dumps(meta))
    with pytest.raises(Exception, match="holds run 'L01-000300-b', not 'L01-000300-a'"):
        ex.registered_points(run, run_dir=other)
