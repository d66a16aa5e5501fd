"""``bore simulate``: a simulated inspection campaign (``sensors.campaign.simulate_campaign``)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ._common import ints
from ._output import fail
from ._help import BoreCommand


def simulate(
    out: Path = typer.Argument(..., metavar="OUT", help="Folder to write the runs into (one sub-folder per run)."),
    launcher: str = typer.Option("L01", help="Launcher id."),
    shots: str = typer.Option("0,300,600", help="Shot counts to inspect at, comma-separated."),
    repeats: int = typer.Option(1, min=1, max=26, help="Inspections per shot count (run ids ...-a, -b, ...)."),
    frames: int = typer.Option(800, min=2, help="Frames per run."),
    points: int = typer.Option(2000, min=60, help="Profile points per frame."),
    profile: Optional[Path] = typer.Option(None, exists=True, dir_okay=False, metavar="FILE", help="Design profile (bore-profile/1 JSON); default: the concave R60 example."),
    seed: int = typer.Option(0, help="Seed of the launcher's features and of the noise."),
    foreign_body: bool = typer.Option(False, "--foreign-body", help="Put a 5 mm foreign body on the left insulator (every run)."),
    point_noise_um: float = typer.Option(10.0, help="Point noise (um, along the laser ray)."),
    force: bool = typer.Option(False, "--force", help="Replace runs that already exist in OUT (default: refuse)."),
):
    """Simulate inspection runs of a launcher whose bore wears with shot count.

    Each run gets its ground truth under truth/. Runs already in OUT are not replaced without --force."""
    from sensors.campaign import simulate_campaign
    from sensors.runformat import load_profile
    from sensors.simulator import ScanConfig

    from sensors.runformat import run_id_for

    shot_list = ints(shots, "--shots")
    there = [out / run_id_for(launcher, sh, r) for sh in shot_list for r in range(repeats)]
    there = [p for p in there if p.exists()]
    if there and not force:
        fail(f"{there[0].absolute()} exists{f' (and {len(there) - 1} more of these runs)' if len(there) > 1 else ''}: "
             "give --force to replace, or another OUT")
    prof = load_profile(profile) if profile else None
    scan = ScanConfig(n_frames=frames, points_per_frame=points, point_noise_um=point_noise_um)

    def progress(path, i, n):
        typer.echo(f"[{i}/{n}] wrote {path}  ({frames} frames x ~{points} points)")

    simulate_campaign(out, launcher_id=launcher, shots=shot_list, repeats=repeats, scan=scan, profile=prof,
                      seed=seed, foreign_body="all" if foreign_body else "none", progress=progress)


def register(app: typer.Typer) -> None:
    app.command(cls=BoreCommand)(simulate)
