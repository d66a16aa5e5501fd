"""``bore simulate``: a simulated inspection campaign (``sensors.campaign.simulate_campaign``)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ._common import ints


def simulate(
    out: Path = typer.Argument(..., help="Folder to write the runs into (one sub-folder per run)."),
    launcher: str = typer.Option("L01", help="Launcher id."),
    shots: str = typer.Option("0,300,600", help="Shot counts to inspect at, comma-separated."),
    repeats: int = typer.Option(1, min=1, max=26, help="Inspections per shot count (run ids ...-a, -b, ...)."),
    frames: int = typer.Option(800, min=2, help="Frames per run."),
    points: int = typer.Option(2000, min=60, help="Profile points per frame."),
    profile: Optional[Path] = typer.Option(None, help="Design profile (bore-profile/1 JSON); default: the concave R60 example."),
    seed: int = typer.Option(0, help="Seed of the launcher's features and of the noise."),
    foreign_body: bool = typer.Option(False, "--foreign-body", help="Put a 5 mm foreign body on the left insulator (every run)."),
    point_noise_um: float = typer.Option(10.0, help="Point noise (um, along the laser ray)."),
):
    """Simulate inspection runs of a launcher whose bore wears with shot count (with ground truth
    under each run's truth/)."""
    from sensors.campaign import simulate_campaign
    from sensors.runformat import load_profile
    from sensors.simulator import ScanConfig

    shot_list = ints(shots, "--shots")
    prof = load_profile(profile) if profile else None
    scan = ScanConfig(n_frames=frames, points_per_frame=points, point_noise_um=point_noise_um)

    def progress(path, i, n):
        typer.echo(f"[{i}/{n}] wrote {path}  ({frames} frames x ~{points} points)")

    simulate_campaign(out, launcher_id=launcher, shots=shot_list, repeats=repeats, scan=scan, profile=prof,
                      seed=seed, foreign_body="all" if foreign_body else "none", progress=progress)


def register(app: typer.Typer) -> None:
    app.command()(simulate)
