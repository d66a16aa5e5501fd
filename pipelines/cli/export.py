"""``bore export``: a stored run as 3-D files (``pipelines.export``)."""
from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from ._common import STORE_HELP, open_store
from ._help import BoreCommand
from ._output import Stages, fail


class PointFormat(str, Enum):
    ply = "ply"
    pcd = "pcd"
    xyz = "xyz"


class MeshFormat(str, Enum):
    ply = "ply"
    obj = "obj"
    glb = "glb"


class DeviationMode(str, Enum):
    cell = "cell"
    point = "point"


def export(
    run_id: str = typer.Argument(..., metavar="RUN_ID", help="The stored run to export."),
    format: Optional[PointFormat] = typer.Option(None, "--format", help="Write the registered points (default "
                                                 "ply when --mesh is not given)."),
    mesh: Optional[MeshFormat] = typer.Option(None, "--mesh", help="Write the deviation grid as a triangulated "
                                              "bore surface."),
    out: Optional[Path] = typer.Option(None, metavar="FILE", help="File to write (default: RUN_ID.FORMAT for points, "
                                       "RUN_ID-surface.FORMAT for the mesh); its suffix must be the format's."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    run_dir: Optional[Path] = typer.Option(None, exists=True, file_okay=False, metavar="DIR",
                                           help="The run folder the points are read from (default: the folder the "
                                                "run was ingested from; the store keeps no points)."),
    deviation: DeviationMode = typer.Option(DeviationMode.cell, "--deviation",
                                            help="A point's deviation: its cell's value of the stored grid (cell), "
                                                 "or its own distance to the design contour (point)."),
    range_um: Optional[float] = typer.Option(None, min=0.001, help="Colour range: -RANGE (deposit, blue) to +RANGE "
                                             "(wear, red) um (default: the run's 99.5th percentile of |deviation|, "
                                             "as the report's map)."),
    displace: float = typer.Option(0.0, help="Mesh vertices moved outward by DISPLACE x deviation (0: on the design "
                                             "contour; 100 shows 50 um of wear as 5 mm of relief)."),
):
    """Write a stored run as 3-D files for CloudCompare, MeshLab or Blender, coloured by deviation.

    Points (--format ply|pcd|xyz): the run's profile points in bore coordinates (x, y, z mm), placed
    with the stored poses and read from the run folder (--run-dir). Mesh (--mesh ply|obj|glb): one
    vertex per cell of the stored deviation grid at the design contour, from the store alone. Colours:
    matplotlib's RdBu_r (blue deposit, white 0, red wear), grey for no value; PLY, PCD, xyz and GLB
    also carry the deviation_um values (pipelines/export.py describes every file)."""
    from pipelines.export import export_run
    from storage.ids import encode_id

    if format is None and mesh is None:
        format = PointFormat.ply
    if format is not None and mesh is not None and out is not None:
        fail("--out names one file: give --format or --mesh with it, not both")
    stages = Stages("export")
    st = open_store(store, create=False)
    jobs = []
    if format is not None:
        jobs.append(("points", format.value, out or Path(f"{encode_id(run_id)}.{format.value}")))
    if mesh is not None:
        jobs.append(("mesh", mesh.value, out or Path(f"{encode_id(run_id)}-surface.{mesh.value}")))
    for kind, fmt, path in jobs:
        stages(f"{'reading the run folder and placing the points' if kind == 'points' else 'building the surface'}")
        e = export_run(st, run_id, path, points=fmt if kind == "points" else None, mesh=fmt if kind == "mesh" else None,
                       run_dir=run_dir, deviation=deviation.value, range_um=range_um, displace=displace)
        if kind == "points":
            extra = f", {e.n_no_value:,} without a value (empty cell, grey)" if e.n_no_value else ""
            typer.echo(f"wrote {e.path.absolute()}: {e.n_items:,} points from {e.source}{extra}; "
                       f"colour = {deviation.value} deviation_um on RdBu_r over +-{e.range_um:.1f} um")
        else:
            typer.echo(f"wrote {e.path.absolute()}: {e.n_items:,} vertices, {e.n_triangles:,} triangles; "
                       f"colour = deviation_um on RdBu_r over +-{e.range_um:.1f} um"
                       f"{f', displaced x{displace:g}' if displace else ''}")


def register(app: typer.Typer) -> None:
    app.command(cls=BoreCommand)(export)
