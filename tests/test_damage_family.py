"""Issue 18 items 1-2: the damage family (sensors.damage, sensors.family), its fixed held-out split, and
``bore bench accuracy --family`` (pipelines.bench.family) on a small member."""
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from analytics.profile import RAIL_REGIONS
from pipelines.bench.family import family_run, json_summary, member_table, select_members, worst_of_split
from pipelines.bench.family_score import fails_of, running_median
from sensors.damage import (AblationBands, Axial, DamagedBore, Gouges, InsulatorDeposit, JunctionDamage,
                            LeaningArmature, Pits, RailDeposits, RailWear, locate)
from sensors.family import (DESIGNS, HELD_OUT, HELD_OUT_SEEDS, MEMBERS, TUNING, TUNING_SEEDS, design_profile,
                            has_unworn_reference, member_bore, simulate_member, true_bore_size_mm)
from sensors.runformat import read_run
from sensors.simulator import LauncherModel, Pit, ScanConfig, save_run, simulate_run

L_MM = 2000.0


def _shapes(profile):
    rail = profile.segments[profile.rails["upper_rail"].segment]
    s_mid = rail.s0_mm + 0.5 * rail.length_mm
    return {
        "centre": RailWear(across="centre"), "narrow": RailWear(across="narrow"), "wide": RailWear(across="wide"),
        "edges": RailWear(across="edges", axial=Axial("muzzle")), "even": RailWear(across="even", axial=Axial("flat")),
        "lean": LeaningArmature(), "junction": JunctionDamage(phase=0.3),
        "insulator-deposit": InsulatorDeposit(), "rail-deposits": RailDeposits(phases=(0.1, 2.0)),
        "gouges": Gouges(sites=((s_mid, 800.0, 40.0, 2.0, 0.1, 0),)),
        "bands": AblationBands(bands=((700.0, 20.0, 0.04),), across="even"),
        "pits": Pits(pits=(Pit(s_mid, 900.0, 0.1, born_shot=0),)),
        "peak": RailWear(across="centre", axial=Axial("peak", peak_at=0.3)),
    }


@pytest.fixture(scope="module")
def grid(profile):
    s = np.linspace(0, profile.perimeter_mm, 1200, endpoint=False)[:, None]
    z = np.linspace(0, L_MM, 201)[None, :]
    return np.broadcast_arrays(s, z)


SHAPES = ["centre", "narrow", "wide", "edges", "even", "lean", "junction", "insulator-deposit", "rail-deposits",
          "gouges", "bands", "pits", "peak"]


def test_the_shape_list_is_complete(profile):
    assert sorted(_shapes(profile)) == sorted(SHAPES)


@pytest.mark.parametrize("name", SHAPES)
def test_every_shape_is_zero_new_and_grows_with_shots(profile, grid, name):
    shape = _shapes(profile)[name]
    loc = locate(profile, grid[0])
    dev = {sh: shape.deviation_mm(loc, grid[1], sh, L_MM) for sh in (0, 600, 3000)}
    assert np.all(dev[0] == 0.0)
    assert np.abs(dev[600]).max() > 1e-3  # at least 1 um somewhere at 600 shots
    assert np.all(np.abs(dev[3000]) >= np.abs(dev[600]) - 1e-12)
    growth = np.abs(dev[3000]).max() / np.abs(dev[600]).max()
    # linear in shots, except gouges and pits, which deepen to their depth over mature_shots
    assert growth > 1.2 if name in ("gouges", "pits") else abs(growth - 5.0) < 1e-9


def test_where_the_shapes_are(profile):
    s = np.linspace(0, profile.perimeter_mm, 4000, endpoint=False)
    loc = locate(profile, s)
    z = np.full(s.shape, 500.0)
    on_rail = loc.rail >= 0
    shapes = _shapes(profile)
    centre = shapes["centre"].deviation_mm(loc, z, 3000, L_MM)
    edges = shapes["edges"].deviation_mm(loc, z, 3000, L_MM)
    junction = shapes["junction"].deviation_mm(loc, z, 3000, L_MM)
    deposits = shapes["rail-deposits"].deviation_mm(loc, z, 3000, L_MM)
    assert np.all(centre[~on_rail] == 0) and np.all(junction[on_rail] == 0)
    rim = on_rail & (np.abs(loc.u) > 0.95)
    mid = on_rail & (np.abs(loc.u) < 0.1)
    assert centre[mid].min() > 10 * centre[rim].max()      # centre wear: nothing at the edges
    assert edges[rim].min() > 2 * edges[mid].max()          # current crowding: most at the edges
    assert junction[~on_rail & (loc.junction_mm < 0.5)].min() > 0          # erosion right at the junction
    assert junction[~on_rail & (np.abs(loc.junction_mm - 2.5) < 0.2)].max() < 0  # Al deposit beside it
    assert np.abs(junction[~on_rail & (loc.junction_mm > 8)]).max() < 1e-3  # < 1 um beyond 8 mm
    assert deposits[on_rail].max() <= 0 < -deposits[on_rail].min()  # deposits are inward
    lean = shapes["lean"].deviation_mm(loc, z, 3000, L_MM)
    assert lean[loc.rail == 0].max() > 3 * lean[loc.rail == 1].max()  # one rail far more worn


def test_shapes_combine_by_summing(profile, grid):
    shapes = _shapes(profile)
    combo = (shapes["edges"], shapes["junction"], shapes["rail-deposits"], shapes["gouges"])
    bore = DamagedBore("L-combo", profile, combo, L_MM)
    loc = locate(profile, grid[0])
    total = sum(d.deviation_mm(loc, grid[1], 1500, L_MM) for d in combo)
    assert np.allclose(bore.deviation_mm(grid[0], grid[1], 1500), total, atol=1e-15)
    assert np.all(bore.deviation_mm(grid[0], grid[1], 0) == 0.0)


def test_the_simulators_model_is_a_member(profile, grid):
    model = LauncherModel.build("L01", profile, seed=4, bore_length_mm=L_MM)
    bore = DamagedBore.from_launcher(model)
    for shots in (0, 600, 3000):
        assert np.abs(bore.deviation_mm(*grid, shots) - model.deviation_mm(*grid, shots)).max() < 1e-12
    assert MEMBERS["sim-model"].damage is None  # built by LauncherModel.build itself
    assert isinstance(member_bore(MEMBERS["sim-model"], 0, 50), LauncherModel)


def test_the_split_is_fixed_and_disjoint():
    assert [m.name for m in TUNING] == [
        "sim-model", "sim-model-fb", "narrow-unequal-R45", "wide-gouged-convex-R80", "crowding-bands-R60",
        "lean-R80", "junction-R60", "rail-deposits-convex-R120", "even-muzzle-R45", "peak-junction-convex-R80",
        "fb-convex-R120", "old-even-R80"]
    assert [m.name for m in HELD_OUT] == [
        "old-bore", "convex-even-deposits", "crowding-unequal-erosion", "narrow-muzzle-bands-R70",
        "lean-lower-convex-R100", "wide-peak-pits-R80", "fb-junction-R45", "gouged-crowding-convex-R120"]
    assert TUNING_SEEDS == (0, 1) and HELD_OUT_SEEDS == (102, 103)
    assert not {m.name for m in TUNING} & {m.name for m in HELD_OUT}
    assert not set(TUNING_SEEDS) & set(HELD_OUT_SEEDS)
    assert {m.design for m in HELD_OUT} - {m.design for m in TUNING} == {"concave-R70-w54-f1", "convex-R100-w46"}
    both = TUNING + HELD_OUT
    assert all(m.design in DESIGNS for m in both)
    assert {m.design.split("-")[0] for m in TUNING} == {m.design.split("-")[0] for m in HELD_OUT} == {"concave", "convex"}
    assert any(m.foreign_body for m in TUNING) and any(m.foreign_body for m in HELD_OUT)
    centres = {dict(m.scan)["occlusion_centre_deg"] for m in both}
    assert {90.0, -90.0, None} <= centres  # occluded sectors on either rail, and drawn per run
    assert [m.name for m, _ in select_members("both")] == [m.name for m in both]
    assert [s for _, s in select_members("held-out")] == [HELD_OUT_SEEDS] * len(HELD_OUT)


def test_unworn_reference_tells_the_members_apart():
    # judged on the truth model only (no method is run): tuning members
    assert has_unworn_reference(MEMBERS["sim-model"]) and has_unworn_reference(MEMBERS["junction-R60"])
    assert not has_unworn_reference(MEMBERS["even-muzzle-R45"]) and not has_unworn_reference(MEMBERS["old-even-R80"])
    assert has_unworn_reference(MEMBERS["even-muzzle-R45"], shots=0)


def test_occlusion_centre_on_a_rail(profile):
    model = LauncherModel.build("L01", profile, seed=0, bore_length_mm=L_MM)
    for centre in (90.0, -90.0):
        sim = simulate_run(model, 0, np.random.default_rng(1),
                           ScanConfig(n_frames=5, points_per_frame=1000, occlusion_deg=20.0, occlusion_centre_deg=centre,
                                      outlier_fraction=0.0))
        f = sim.points["frame"]
        roll, tx, ty = sim.truth.roll_rad[f], sim.truth.tx_mm[f], sim.truth.ty_mm[f]
        x, y = sim.points["x_mm"].astype(float), sim.points["y_mm"].astype(float)
        bx = np.cos(roll) * x - np.sin(roll) * y + tx - profile.centroid[0]
        by = np.sin(roll) * x + np.cos(roll) * y + ty - profile.centroid[1]
        ang = np.rad2deg(np.arctan2(by, bx))
        off = np.abs(np.mod(ang - centre + 180, 360) - 180)
        assert off.min() > 9.0 and (off < 12.0).any()
    # the default still draws the sector per run from the rng: the same stream as before
    a = simulate_run(model, 0, np.random.default_rng(2), ScanConfig(n_frames=5, points_per_frame=500))
    b = simulate_run(model, 0, np.random.default_rng(2), ScanConfig(n_frames=5, points_per_frame=500))
    assert np.array_equal(a.points["x_mm"], b.points["x_mm"])


def test_designs_build_and_true_size():
    for name in DESIGNS:
        p = design_profile(name)
        assert set(RAIL_REGIONS) <= set(p.regions)
    bore = member_bore(MEMBERS["even-muzzle-R45"], 0, 100)
    h0 = true_bore_size_mm(bore, 0, "height", 0.0, 400.0)
    assert abs(float(h0) - 68.0) < 1e-6  # apex 34 mm each side
    h = true_bore_size_mm(bore, 3000, "height", 0.0, 400.0)
    loc_u = bore.deviation_mm(np.array([profile_apex(bore, "upper_rail"), profile_apex(bore, "lower_rail")]),
                              np.array([400.0, 400.0]), 3000)
    assert abs(float(h) - 68.0 - loc_u.sum()) < 1e-6
    assert abs(float(true_bore_size_mm(bore, 0, "width", 5.0, 400.0)) - 40.0) < 1e-6


def profile_apex(bore, rail):
    seg = bore.profile.segments[bore.profile.rails[rail].segment]
    return seg.s0_mm + 0.5 * seg.length_mm


def test_a_member_run_round_trips(tmp_path):
    member = MEMBERS["junction-R60"]
    sim = simulate_member(member, 1500, 0, 20, 400)
    d = save_run(sim, tmp_path / "run")
    run = read_run(d)
    assert run.n_frames == 20 and run.n_points_total == sim.points["frame"].size
    model = json.loads((d / "truth" / "model.json").read_text())
    assert [x["type"] for x in model["launcher"]["damage"]] == ["RailWear", "JunctionDamage"]
    assert model["launcher"]["damage"][1]["phase"] is not None  # realised: the truth says what the bore has
    grid = pq.read_table(d / "truth" / "grid.parquet")
    from analytics.deviation import ContourBins
    bins = ContourBins.for_profile(sim.launcher.profile, 1.0)
    truth = sim.truth_grid_um(bins.centres_mm, bins.width_mm)
    assert np.allclose(grid.column("deviation_um").to_numpy().reshape(truth.shape), truth, atol=1e-3)
    frames = pq.read_table(d / "truth" / "frames.parquet")
    assert np.allclose(frames.column("ty_mm").to_numpy(), sim.truth.ty_mm)
    # the same member, seed and shots: the same run
    again = simulate_member(member, 1500, 0, 20, 400)
    assert np.array_equal(again.points["x_mm"], sim.points["x_mm"])


def test_the_bench_on_a_small_member():
    row = family_run(MEMBERS["sim-model-fb"], 600, 0, 30, points_per_frame=1000)
    assert row["blocking_ok"] and row["unworn"]
    assert 0 < row["pose_p99_um"] < 30 and 0 < row["tx_p99_um"] < 20 and row["roll_p99_mrad"] < 0.5
    assert np.isfinite([row[k] for k in ("ty_hf_p99_um", "grid_p99_um", "insulator_p99_um", "side_rms_um",
                                         "arch_rms_um", "fb_min_um")]).all()
    assert -5100 < row["fb_min_um"] <= row["fb_max_um"] < -4900
    assert row["insulator_p99_um"] != row["grid_p99_um"]  # the insulator cells, not every cell
    # the default states the pose's uncertainty: its coverage is scored
    assert 0.9 <= row["ty_coverage"] <= 1.0 and 0.9 <= row["cell_coverage"] <= 1.0
    table = member_table([row])
    assert len(table) == 1 and table[0]["member"] == "sim-model-fb"
    worst = worst_of_split(table, "tuning")
    assert any(w["figure"] == "pose_p99_um" and w["members"] == "unworn" for w in worst)
    json.dumps(json_summary([row]))  # --json: serialisable


def test_fails_names_the_exceeded_targets():
    row = {"blocking_ok": False, "tx_p99_um": 3.0, "roll_p99_mrad": 0.3, "ty_hf_p99_um": 12.0, "side_rms_um": 2.0,
           "insulator_p99_um": 5.0, "size_p99_um": float("nan"), "unworn": True, "pose_p99_um": 11.0,
           "grid_p99_um": 5.0, "arch_rms_um": 2.0, "ty_coverage": float("nan"), "cell_coverage": float("nan"),
           "arch_coverage": float("nan"), "fb_min_um": -5030.0, "fb_max_um": -4990.0}
    fails, missing = fails_of(row, has_fb=True)
    assert fails.split(",") == ["refused", "roll", "ty-hf", "pose", "fb"] and missing == "size"
    fails, missing = fails_of(dict(row, unworn=False, ty_coverage=0.5, cell_coverage=0.95), has_fb=False)
    assert fails.split(",") == ["refused", "roll", "ty-hf", "ty-cov"] and missing == "size,arch-cov"


def test_frame_to_frame_part_of_the_offset():
    rng = np.random.default_rng(0)
    slow = 40.0 * np.sin(np.linspace(0, 3, 300))           # a long-wave offset (wear): not frame to frame
    jitter = np.where(rng.uniform(size=300) < 0.1, 60.0, 0.0)  # frames that jump
    assert np.abs(slow - running_median(slow, 11)).max() < 1.0
    hf = (slow + jitter) - running_median(slow + jitter, 11)
    assert np.percentile(np.abs(hf), 99) > 50.0


def test_the_scorer_takes_optional_columns_when_they_appear(tmp_path):
    """poses.ty_u95_um, deviation.u95_um, straightness.arch_u95_um and a bore_size dataset (added by
    later work) are scored as soon as they exist."""
    import pyarrow as pa

    from pipelines.bench.family import ingest_in_process
    from pipelines.bench.family_score import score_run

    member = MEMBERS["junction-R60"]
    sim = simulate_member(member, 1500, 0, 25, 800)
    d = save_run(sim, tmp_path / "run")
    from analytics.registration import RegistrationConfig
    from pipelines.config import PipelineConfig
    # a registration that states no uncertainty (the columns exist, NULL): nothing to score
    _, results, tables, checks = ingest_in_process(d, PipelineConfig(registration=RegistrationConfig(refine="wear")))
    base = score_run(sim, results, tables, checks, unworn=True)
    assert np.isnan(base["ty_coverage"]) and np.isnan(base["cell_coverage"])
    assert 0 < base["size_p99_um"] <= 20.0          # the stored bore_size dataset, scored

    def with_col(t, name, values):
        t = t.drop([name]) if name in t.column_names else t
        return t.append_column(name, pa.array(np.asarray(values, float)))
    n_p, n_d, n_s = (tables[k].num_rows for k in ("poses", "deviation", "straightness"))
    frames = tables["straightness"].column("frame").to_numpy()
    x = np.linspace(-10, 10, 5)
    fr = np.repeat(frames, x.size)
    true_h = true_bore_size_mm(sim.launcher, sim.shots, "height", np.tile(x, frames.size), sim.truth.z_mm[fr])
    for wide, u95 in ((1e6, 1.0), (0.0, 0.0)):
        t = dict(tables, poses=with_col(tables["poses"], "ty_u95_um", np.full(n_p, wide)),
                 deviation=with_col(tables["deviation"], "u95_um", np.full(n_d, wide)),
                 straightness=with_col(tables["straightness"], "arch_u95_um", np.full(n_s, wide)),
                 bore_size=pa.table({"frame": fr, "x_mm": np.tile(x, frames.size), "height_mm": true_h + 0.004}))
        row = score_run(sim, results, t, checks, unworn=False)
        for key in ("ty_coverage", "arch_coverage", "cell_coverage"):  # (the chord's end frames read 0 error)
            assert row[key] == 1.0 if u95 else row[key] < 0.1
        assert abs(row["size_p99_um"] - 4.0) < 1e-6
        assert ("ty-cov" in row["fails"]) == (u95 == 0.0) and "size" not in row["missing"]
