"""The Open3D peer of a whole ``bore ingest`` (``bore bench ingest``, issue 21): a script that
registers every frame of a run with Open3D, as a user without ``bore`` would.

``python -m pipelines.bench.open3d_peer RUN_DIR OUT.parquet`` reads the run (``sensors.runformat``:
the same reading and checks as ``bore ingest``), registers its frames one at a time with Open3D's
point-to-point ICP against a 0.05 mm sampling of the design profile, started from the identity
(Open3D has no coarse stage: correspondences up to 5 mm, to reach the 4 degrees of roll and 2 mm of
offset of a trolley; ``pipelines.bench.registration.open3d_icp``, the "Open3D alone" row of ``bore
bench registration``), and writes one pose per frame (frame, roll_rad, tx_mm, ty_mm) to OUT.

It does less than ``bore ingest`` (no deviation grid, straightness, checks, catalog or launcher
refresh), so the speed-up measured against it understates ours. ``bore bench ingest`` times it in
a fresh process, like the ``bore ingest`` it is compared with.
"""
from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["main", "register_run_open3d"]

#: Open3D's correspondence distance from the identity pose (mm), as ``bore bench registration``'s peer.
MAX_DISTANCE_MM = 5.0


def register_run_open3d(run_dir: Path):
    """(frame numbers, roll_rad, t_mm (F, 2)) of every frame of the run at ``run_dir``, by Open3D."""
    import numpy as np

    from analytics.frames import PaddedFrames
    from sensors.runformat import read_run

    from .registration import open3d_icp

    run = read_run(run_dir)
    frames = run.points if isinstance(run.points, PaddedFrames) else run.points.padded()
    f = frames.n_frames
    roll, t = open3d_icp(frames, run.profile, np.zeros(f), np.zeros((f, 2)), max_distance_mm=MAX_DISTANCE_MM)
    return run.frame, roll, t


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m pipelines.bench.open3d_peer RUN_DIR OUT.parquet", file=sys.stderr)
        return 2
    import pyarrow as pa
    import pyarrow.parquet as pq

    frame, roll, t = register_run_open3d(Path(args[0]))
    pq.write_table(pa.table({"frame": frame, "roll_rad": roll, "tx_mm": t[:, 0], "ty_mm": t[:, 1]}), args[1])
    return 0


if __name__ == "__main__":
    sys.exit(main())
