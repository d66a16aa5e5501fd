"""The trolley side (issue 6): ``bore calibrate``, ``bore simulate-trolley``, ``bore extract``,
``bore acquire`` -- thin wrappers over ``pipelines.trolley``, ``sensors.raw`` and the ingest service."""
from __future__ import annotations

import time
from pathlib import Path
from typing import List, Optional

import typer

from ._common import LIMITS_HELP, STORE_HELP, floats, ingest_batch
from ._help import BoreCommand
from ._output import Counter, print_table, rows_table


def calibrate(
    images: List[Path] = typer.Argument(..., exists=True, dir_okay=False, metavar="IMAGE", help="Checkerboard images (PNG/TIFF...), the board at varied angles, at least 3."),
    plane: List[Path] = typer.Option(..., "--plane", exists=True, dir_okay=False, metavar="IMAGE", help="Image(s) of the board held in the laser plane (repeat the option for more)."),
    out: Path = typer.Option(Path("calibration.json"), help="Calibration file to write (bore-calibration/1)."),
    board: str = typer.Option("9x6", help="Inner corners of the checkerboard, COLSxROWS."),
    square_mm: float = typer.Option(8.0, help="Checkerboard square size (mm)."),
    plane_origin_mm: str = typer.Option("-32,-20", help="Laser-plane position (x_mm,y_mm) of the plane target's first inner corner."),
):
    """Calibrate the trolley camera from checkerboard images and write the calibration file.

    Intrinsics and distortion from checkerboard views (Zhang), then the laser-plane homography (eq. 2) from views of the board held in the laser plane. Prints the
    reprojection error per view and writes the calibration file."""
    from pipelines.trolley import calibrate_files, parse_board

    origin = tuple(floats(plane_origin_mm, "--plane-origin-mm", count=2))
    rep = calibrate_files(images, plane, parse_board(board, square_mm), origin)
    rep.camera.save(out)
    cam = rep.camera
    used = [p for p in images if not any(r.startswith(f"{p}:") for r in rep.rejected)]
    used_plane = [p for p in plane if not any(r.startswith(f"{p}:") for r in rep.rejected)]
    kinds = ["checkerboard"] * len(used) + ["laser plane"] * len(rep.plane_view_rms_px)
    print_table(rows_table([{"view": str(p), "kind": k, "rms_px": round(v, 4)}
                            for p, k, v in zip(used + used_plane, kinds, rep.view_rms_px + rep.plane_view_rms_px)]))
    for r in rep.rejected:
        typer.echo(f"  not used: {r}")
    k, d = cam.K, cam.dist
    typer.echo(f"fx_px {k[0, 0]:.3f}  fy_px {k[1, 1]:.3f}  cx_px {k[0, 2]:.3f}  cy_px {k[1, 2]:.3f}  "
               f"k1 {d[0]:.5f} k2 {d[1]:.5f} p1 {d[2]:.6f} p2 {d[3]:.6f}")
    typer.echo(f"reprojection rms_px: intrinsics {cam.intrinsics_rms_px:.4f} ({cam.n_views} views), "
               f"laser plane {cam.plane_rms_px:.4f}; plane scale {cam.mm_per_px():.4f} mm per px")
    typer.echo(f"wrote {out}")


def simulate_trolley(
    out: Path = typer.Argument(..., metavar="OUT", help="Folder to write into."),
    launcher: str = typer.Option("L01", help="Launcher id."),
    shots: int = typer.Option(600, min=0, help="Shot count of the simulated bore."),
    frames: int = typer.Option(20, min=2, help="Frames (camera images) of the raw run."),
    seed: int = typer.Option(0, help="Seed of the launcher and the noise."),
    boards: bool = typer.Option(False, "--boards", help="Also render calibration images (checkerboards) into OUT/calibration-images."),
):
    """The virtual trolley: render a raw run of camera images of a simulated bore.

    The raw run is bore-raw-run/1; with --boards also checkerboard images to try 'bore calibrate' on."""
    from pipelines.trolley import simulate_boards, simulate_trolley_run

    path = simulate_trolley_run(out, launcher, shots, frames, seed)
    typer.echo(f"wrote raw run {path} ({frames} frames, 1280 x 1024 px)")
    if boards:
        b = simulate_boards(out / "calibration-images", seed=seed)
        typer.echo(f"wrote {len(b['boards'])} checkerboard images and {b['plane'][0]} into {out / 'calibration-images'}; try:\n"
                   f"  bore calibrate {out / 'calibration-images'}/board-*.png --plane {b['plane'][0]} --out calibration.json")


def extract(
    raw_run: Path = typer.Argument(..., exists=True, file_okay=False, metavar="RAW_RUN", help="Raw run folder (bore-raw-run/1: images/, calibration.json, frames.parquet)."),
    out_run: Path = typer.Argument(..., metavar="OUT_RUN", help="bore-run/1 run folder to write (replaced if it exists)."),
    workers: int = typer.Option(2, min=1, help="Threads decoding and extracting images."),
):
    """Turn a raw run's camera images into a bore-run/1 run.

    The ring stripe and the dot-laser spot of every image are extracted in laser-plane mm ('bore
    ingest' also accepts raw runs directly). Progress on stderr: a line every 2 s at most."""
    from sensors.raw import extract_raw_run

    counters = {}

    def progress(k, n):
        counters.setdefault("c", Counter("extracted frames", n))(k)

    t0 = time.perf_counter()
    path = extract_raw_run(raw_run, out_run, workers=workers, progress=progress)
    typer.echo(f"wrote {path} in {time.perf_counter() - t0:.1f} s")


def acquire(
    trolley: str = typer.Option(..., help="Trolley controller port: /dev/ttyUSB0, socket://host:port, or sim:// for the virtual trolley "
                                          "(sim://?silent_after=N&corrupt_at=i,j&time_scale=X injects faults / speeds the clock)."),
    rangefinder: str = typer.Option(..., help="Rangefinder port (as --trolley)."),
    camera: str = typer.Option(..., help="Camera source: sim:// (the virtual trolley's camera) or a folder of images to replay."),
    out: Path = typer.Option(..., help="Raw run folder to write (must be new or empty)."),
    turntable: Optional[str] = typer.Option(None, help="Turntable port of the spatial positioning device (homed at the start)."),
    frames: int = typer.Option(20, min=1, help="Frames to record (one per 6 mm step)."),
    calibration: Optional[Path] = typer.Option(None, help="Calibration file (bore-calibration/1); default for sim://: the virtual camera's."),
    profile: Optional[Path] = typer.Option(None, help="Design profile; default: the concave R60 example."),
    launcher: str = typer.Option("L01", help="Launcher id."),
    shots: int = typer.Option(600, min=0, help="Shot count of the launcher at this inspection."),
    run_id: Optional[str] = typer.Option(None, help="Run id (default LAUNCHER-SHOTS-a)."),
    settle_s: float = typer.Option(0.2, min=0, help="Wait after each step before capturing (s)."),
    timeout_s: float = typer.Option(0.5, min=0.01, help="Device answer timeout per attempt (s)."),
    retries: int = typer.Option(2, min=0, help="Further attempts after a timeout or a bad checksum."),
    seed: int = typer.Option(0, help="Seed of the virtual trolley's bore and noise."),
    force: bool = typer.Option(False, "--force", help="Replace OUT if it is not empty."),
    ingest: bool = typer.Option(False, "--ingest/--no-ingest", help="After a complete acquisition, ingest the raw run "
                                                                    "into the store as 'bore ingest' does."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP + " Used with --ingest."),
    config: Optional[Path] = typer.Option(None, help="Stage settings (JSON) for --ingest; default $BORE_CONFIG."),
    limits: Optional[Path] = typer.Option(None, help=LIMITS_HELP + " Used with --ingest."),
):
    """Record a raw run from the trolley's devices, step by step, with live registration numbers.

    Each step moves, settles, captures and ranges, with a progress bar; DONE is written only after the last frame, so an interrupted or failed
    acquisition is never ingested. With --ingest the recorded run is then ingested."""
    from analytics.errors import BoreError
    from pipelines.trolley import Ports, acquisition_meta, run_acquisition

    meta = acquisition_meta(launcher, shots, run_id, virtual=trolley.startswith("sim://"))
    try:
        path, retried = run_acquisition(Ports(trolley, rangefinder, camera, turntable), out, meta, frames, settle_s,
                                        timeout_s, retries, calibration, profile, seed,
                                        _progress_printer(out, profile, frames), overwrite=force)
    except BoreError as exc:
        typer.echo(f"error: {exc}", err=True)
        typer.echo(f"acquisition stopped: {out} is incomplete (no DONE) and will not be ingested", err=True)
        raise typer.Exit(1)
    extra = ", ".join(f"{k} {v}" for k, v in retried.items() if v)
    typer.echo(f"wrote {path} ({frames} frames, DONE){'; retried: ' + extra if extra else ''}")
    if ingest:
        raise typer.Exit(ingest_batch([path], store, config, limits, front_end="acquire").exit_code)


def _progress_printer(out: Path, profile: Optional[Path], frames: int):
    """The per-frame line of ``bore acquire``: a progress bar and ``pipelines.trolley.preview``'s numbers."""
    from pipelines.trolley import preview
    from sensors.camera import CameraModel
    from sensors.runformat import default_profile_path, load_profile

    prof = load_profile(profile or default_profile_path())
    state = {}

    def on_frame(rec):
        if "camera" not in state:  # the acquisition writes the calibration before the first frame
            state["camera"] = CameraModel.load(out / "calibration.json")
        pv = preview(rec.image, state["camera"], prof)
        done = rec.frame + 1
        bar = "#" * int(30 * done / frames) + "." * (30 - int(30 * done / frames))
        reg = (f"rms_um {pv['rms_um']:6.2f} roll_mrad {pv['roll_mrad']:7.3f} tx_mm {pv['tx_mm']:7.4f} ty_mm {pv['ty_mm']:7.4f}"
               if "rms_um" in pv else f"not registered: {pv.get('error')}")
        typer.echo(f"[{bar}] {done}/{frames}  z_mm {rec.z_trolley_mm:8.2f}  range_mm {rec.range_mm:8.3f}  "
                   f"points {pv['points']:5d}  {reg}")
    return on_frame


def register(app: typer.Typer) -> None:
    app.command(cls=BoreCommand)(calibrate)
    app.command("simulate-trolley", cls=BoreCommand)(simulate_trolley)
    app.command(cls=BoreCommand)(extract)
    app.command(cls=BoreCommand)(acquire)
