"""``bore export``: a stored run as 3-D files for CloudCompare, MeshLab and Blender.

What comes from where:

- the **mesh** (``--mesh ply|obj|glb``) is the store alone: the run's deviation grid (``deviation``),
  its design profile (``profile.json``) and bin width (``runs.bin_mm``), built by
  :func:`analytics.surface.deviation_mesh`;
- the **points** (``--format ply|pcd|xyz``) are not in the store (it keeps poses and the grid, not
  the 1-2 M profile points of a run): they are read again from the run folder, ``--run-dir``, by
  default the folder the run was ingested from (``runs.source_path``), through the same reader as
  the ingest (a raw ``bore-raw-run/1`` is extracted again), and placed with the *stored* poses.
  The folder must hold the same run: same ``run_id``, and every frame with the number of points the
  store recorded (``poses.n_points``); otherwise the export is refused.

Files (coordinates in mm in bore coordinates, except GLB; colours :func:`analytics.surface.deviation_rgb`):

=========  ====================================================================================
``ply``    points: binary PLY, double x y z, uchar red green blue, float ``scalar_deviation_um``
           (CloudCompare's name for a scalar field: it loads it as the field ``deviation_um``; a
           property without the ``scalar_`` prefix it does not load), written by Open3D
``pcd``    points: binary PCD, fields x y z (double), rgb, ``deviation_um``, written by Open3D
``xyz``    points: text, ``x,y,z,r,g,b,deviation_um`` a line (r g b 0-255), after a
           ``//X,Y,Z,R,G,B,deviation_um`` header line: CloudCompare's ASCII layout with a comma
           separator, the one CloudCompare 2.11 (Debian 12) takes the field's name from (with spaces
           it names the field ``Scalar field``; it shows ``_`` as a space: ``deviation um``).
           Open3D's xyz reader takes spaces only: ``numpy.loadtxt(f, delimiter=",", comments="//")``
mesh       ``ply`` (``scalar_deviation_um`` and ``quality``), ``obj`` (colours only), ``glb`` (metres,
           ``_DEVIATION_UM``): written by :mod:`pipelines.mesh_files` (why not by Open3D: see there)
=========  ====================================================================================

Every file is written to a temporary name beside it and renamed into place: a reader never sees
half a file, and a failed export leaves what was there.
"""
from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analytics.deviation import ContourBins
from analytics.errors import BoreError, StoreError
from analytics.profile import BoreProfile
from analytics.surface import BoreMesh, bore_points, cell_lookup, default_range_um, deviation_mesh, deviation_rgb

from .mesh_files import WRITERS

POINT_FORMATS = ("ply", "pcd", "xyz")
#: The per-point value's name in a PLY: CloudCompare loads a vertex property as a scalar field only
#: when its name contains "scal", and drops the prefix ``scalar_`` (its own PLY writer adds it).
PLY_VALUE = "scalar_deviation_um"
XYZ_HEADER = "//X,Y,Z,R,G,B,deviation_um"
MESH_FORMATS = ("ply", "obj", "glb")
DEVIATION_MODES = ("cell", "point")


@dataclass(frozen=True)
class StoredRun:
    """What the store holds of one run for an export."""

    run_id: str
    source_path: str | None
    bin_mm: float
    profile: BoreProfile
    min_points_per_frame: int
    poses: dict      # frame, z_mm, roll_rad, tx_mm, ty_mm, n_points (arrays)
    cells: dict      # frame, z_mm, bin, s_mm, deviation_um (arrays, ordered by frame, bin)

    @property
    def range_um(self) -> float:
        """The colour range of the run (as the report's deviation map): 99.5th percentile of |deviation|."""
        return default_range_um(self.cells["deviation_um"])


@dataclass(frozen=True)
class PointCloud:
    """Registered points: ``xyz_mm`` (N, 3) bore coordinates, ``frame`` (N,) frame number,
    ``deviation_um`` (N,) (NaN where the cell is empty, in ``cell`` mode)."""

    xyz_mm: np.ndarray
    frame: np.ndarray
    deviation_um: np.ndarray
    source: Path


def load_stored_run(store, run_id: str) -> StoredRun:
    """The run's row, poses, deviation grid, design profile and settings from the store."""
    rows = store.query("SELECT source_path, bin_mm FROM runs WHERE run_id = ?", [run_id]).to_pylist()
    if not rows:
        raise StoreError(f"run {run_id!r} is not in the store", file=str(store.root))
    doc = json.loads(store.read_run_bytes(run_id, "profile.json"))
    profile = BoreProfile.from_dict(doc)
    cfg = json.loads(store.read_run_bytes(run_id, "config.json")).get("config", {})
    poses = store.read_run_table(run_id, "poses", ["frame", "z_mm", "roll_rad", "tx_mm", "ty_mm", "n_points"])
    poses = poses.take(np.argsort(poses.column("frame").to_numpy(), kind="stable"))  # registered, then skipped
    cells = store.query("SELECT frame, z_mm, bin, s_mm, deviation_um FROM deviation WHERE run_id = ? "
                        "ORDER BY frame, bin", [run_id])
    return StoredRun(run_id, rows[0]["source_path"], float(rows[0]["bin_mm"]), profile,
                     int(cfg.get("min_points_per_frame", 50)),
                     {c: poses.column(c).to_numpy(zero_copy_only=False) for c in poses.column_names},
                     {c: cells.column(c).to_numpy(zero_copy_only=False) for c in cells.column_names})


def stored_mesh(run: StoredRun, displace: float = 0.0) -> BoreMesh:
    """The run's deviation grid as a bore surface (:func:`analytics.surface.deviation_mesh`)."""
    c = run.cells
    n_bins = ContourBins.for_profile(run.profile, run.bin_mm).n_bins
    return deviation_mesh(run.profile, c["frame"], c["z_mm"], c["bin"], c["s_mm"], c["deviation_um"], n_bins, displace)


def registered_points(run: StoredRun, run_dir: Path | None = None, deviation: str = "cell") -> PointCloud:
    """The run's points in bore coordinates: read from ``run_dir`` (default: where it was ingested
    from), placed with the stored poses; ``deviation`` ``cell`` (the stored grid value of the
    point's cell) or ``point`` (its own signed distance to the design contour)."""
    from pipelines.config import PipelineConfig
    from pipelines.service import validate

    if deviation not in DEVIATION_MODES:
        raise ValueError(f"deviation must be one of {DEVIATION_MODES}, got {deviation!r}")
    src = Path(run_dir) if run_dir is not None else (Path(run.source_path) if run.source_path else None)
    if src is None or not src.exists():
        where = f"the folder it was ingested from, {src}, does not exist" if src else "no source folder is recorded"
        raise BoreError(f"run {run.run_id}: its points are not in the store and {where}; "
                        "name the run folder with --run-dir")
    got = validate(src, PipelineConfig(min_points_per_frame=run.min_points_per_frame))
    if got.meta.run_id != run.run_id:
        raise BoreError(f"holds run {got.meta.run_id!r}, not {run.run_id!r}", file=str(src))
    p = run.poses
    pos = np.searchsorted(p["frame"], got.frame)
    pos = np.clip(pos, 0, p["frame"].size - 1)
    missing = p["frame"][pos] != got.frame
    if missing.any() or np.any(p["n_points"][pos] != got.points.counts):
        bad = int(np.flatnonzero(missing | (p["n_points"][pos] != got.points.counts))[0])
        raise BoreError(f"frame {int(got.frame[bad])} has {int(got.points.counts[bad])} points, the store recorded "
                        f"{int(p['n_points'][pos[bad]]) if not missing[bad] else 'none'}: not the run that was "
                        "ingested (re-ingest it, or name the right folder with --run-dir)", file=str(src))
    roll, t, z = p["roll_rad"][pos], np.column_stack([p["tx_mm"][pos], p["ty_mm"][pos]]), p["z_mm"][pos]
    ok = np.isfinite(roll) & np.isfinite(z)          # frames registered (skipped ones have no pose)
    mask = got.points.mask & ok[:, None]
    fpos = np.broadcast_to(np.arange(got.n_frames)[:, None], mask.shape)[mask]
    xyz = bore_points(got.points.xy[mask], fpos, roll, t, z)
    closest = run.profile.closest(np.ascontiguousarray(xyz[:, :2]))
    frames = got.frame[fpos]
    if deviation == "point":
        dev = 1000.0 * closest.distance_mm
    else:
        bins = ContourBins.for_profile(run.profile, run.bin_mm)
        c = run.cells
        dev = cell_lookup(c["frame"], c["bin"], c["deviation_um"], frames, bins.index(closest.segment, closest.s_mm))
    return PointCloud(xyz, frames, dev, src)


# ---------------------------------------------------------------------------- writing
def _check_suffix(out: Path, fmt: str, what: str) -> None:
    if out.suffix.lower() != f".{fmt}":
        raise BoreError(f"expected a file ending in .{fmt} for {what} {fmt}", file=str(out))
    if out.is_dir():
        raise BoreError(f"is a folder; expected a file ending in .{fmt} for {what} {fmt}", file=str(out))


def _o3d():
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def _u8(rgb: np.ndarray) -> np.ndarray:
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


@contextmanager
def atomic_path(out: Path):
    """A temporary path beside ``out`` (same suffix, for writers that go by it), renamed to ``out``
    when the block succeeds and removed when it fails."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.stem}.", suffix=out.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp's 0600: an export is for others to open
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_points(out: Path, fmt: str, cloud: PointCloud, rgb: np.ndarray) -> Path:
    """Write ``cloud`` with colours ``rgb`` (N, 3) in [0, 1] as ``fmt`` (see the module's table)."""
    out = Path(out)
    _check_suffix(out, fmt, "--format")
    if fmt not in POINT_FORMATS:
        raise ValueError(f"point format must be one of {POINT_FORMATS}, got {fmt!r}")
    with atomic_path(out) as tmp:
        if fmt == "xyz":
            cols = np.column_stack([cloud.xyz_mm, _u8(rgb), cloud.deviation_um])
            np.savetxt(tmp, cols, fmt=["%.6f", "%.6f", "%.6f", "%d", "%d", "%d", "%.3f"], delimiter=",",
                       header=XYZ_HEADER, comments="")
            return out
        o3d = _o3d()
        pc = o3d.t.geometry.PointCloud()
        pc.point.positions = o3d.core.Tensor(np.ascontiguousarray(cloud.xyz_mm, np.float64))
        pc.point.colors = o3d.core.Tensor(_u8(rgb))
        pc.point[PLY_VALUE if fmt == "ply" else "deviation_um"] = o3d.core.Tensor(
            np.ascontiguousarray(cloud.deviation_um, np.float32)[:, None])
        if not o3d.t.io.write_point_cloud(str(tmp), pc, write_ascii=False, compressed=False):
            raise BoreError("Open3D could not write the point cloud", file=str(out))
    return out


def write_mesh(out: Path, fmt: str, mesh: BoreMesh, rgb: np.ndarray, range_um: float) -> Path:
    """Write ``mesh`` with vertex colours ``rgb`` (V, 3) in [0, 1] (on the colour range ``range_um``)
    as ``fmt`` (:mod:`pipelines.mesh_files`)."""
    out = Path(out)
    _check_suffix(out, fmt, "--mesh")
    if fmt not in MESH_FORMATS:
        raise ValueError(f"mesh format must be one of {MESH_FORMATS}, got {fmt!r}")
    with atomic_path(out) as tmp:
        WRITERS[fmt](tmp, mesh, rgb, range_um, name=out.stem)
    return out


@dataclass(frozen=True)
class Exported:
    """What :func:`export_run` wrote: the file, what it holds, and the colour range used."""

    path: Path
    kind: str          # "points" or "mesh"
    n_items: int       # points, or vertices
    n_triangles: int
    n_no_value: int    # points without a deviation value (their cell is empty)
    range_um: float
    source: Path | None = None


def export_run(store, run_id: str, out: Path, points: str | None = None, mesh: str | None = None,
               run_dir: Path | None = None, deviation: str = "cell", range_um: float | None = None,
               displace: float = 0.0) -> Exported:
    """Write run ``run_id`` of ``store`` to ``out``: its registered points as ``points`` (ply, pcd,
    xyz) or its deviation grid as a ``mesh`` (ply, obj, glb), exactly one of them. Colours on
    ``RdBu_r`` over +-``range_um`` (default: the run's 99.5th percentile of |deviation|, as the report)."""
    if (points is None) == (mesh is None):
        raise ValueError("export_run writes points or a mesh: give exactly one of points=, mesh=")
    run = load_stored_run(store, run_id)
    rng = float(range_um) if range_um is not None else run.range_um
    if points is not None:
        if points not in POINT_FORMATS:
            raise ValueError(f"point format must be one of {POINT_FORMATS}, got {points!r}")
        _check_suffix(Path(out), points, "--format")
        cloud = registered_points(run, run_dir, deviation)
        path = write_points(out, points, cloud, deviation_rgb(cloud.deviation_um, rng))
        return Exported(path, "points", int(cloud.xyz_mm.shape[0]), 0, int(np.isnan(cloud.deviation_um).sum()),
                        rng, cloud.source)
    _check_suffix(Path(out), mesh, "--mesh")
    surf = stored_mesh(run, displace)
    path = write_mesh(out, mesh, surf, deviation_rgb(surf.deviation_um, rng), rng)
    return Exported(path, "mesh", surf.n_vertices, int(surf.triangles.shape[0]), 0, rng)
