"""The guard of issue 18: a compact damage family through the ingest path, against the targets of
item 4 (``FAMILY_ACCEPTANCE``), and proof that the guard can fail (the former default, per-frame
``refine = "wear"``, on a member with junction erosion and rails worn to their edges).

Members of the *tuning* split only (sensors/family.py): the guard is what the method was chosen on,
not its evidence; the held-out figures are `bore bench accuracy --family --split held-out`
(docs/accuracy.md). 100 frames each, at the shots where each member is hardest."""
import numpy as np
import pytest

from analytics.registration import RegistrationConfig
from pipelines.bench.family import family_run
from pipelines.bench.family_score import fails_of
from pipelines.config import PipelineConfig
from sensors.family import TUNING

MEMBERS = {m.name: m for m in TUNING}
N_FRAMES = 100
#: (member, shots): clean rail edges with unequal narrow wear; junction erosion with even wear to the
#: edges; an armature's lean; current crowding with ablation bands; the simulator's bore with a body
GUARD = [pytest.param("narrow-unequal-R45", 3000, marks=pytest.mark.xfail(
             strict=True, reason="known shortfall of issue 18: pose p99 12.4 um against 10 (150 frames): the rails' Legendre "
                                 "wear model misfits a narrow, unequal wear peak, and the misfit reaches the offset (its "
                                 "stated u95, ~70 um, covers it); grid_difference_terms = 7 meets it but doubles the ty "
                                 "error on sparse profiles, so it is not the default (docs/accuracy.md, round 5)")),
         ("old-even-R80", 3000), ("lean-R80", 3000), ("crowding-bands-R60", 3000), ("sim-model-fb", 600)]


@pytest.mark.parametrize("name,shots", GUARD)
def test_the_default_meets_every_target(name, shots):
    member = MEMBERS[name]
    row = family_run(member, shots, 0, N_FRAMES)
    fails, _missing = fails_of(row, has_fb=member.foreign_body)
    assert fails == "", f"{name} at {shots} shots exceeds: {fails} ({ {k: row[k] for k in sorted(row) if k.endswith(('_um', '_mrad', 'coverage'))} })"
    assert row["blocking_ok"]


def test_the_guard_fails_for_the_former_default_on_junction_erosion():
    """refine = "wear" (the default before issue 18) assumes clean rail edges: on a bore worn to its
    edges with eroded junctions it lets the offset jump from frame to frame, and the guard says so."""
    config = PipelineConfig(registration=RegistrationConfig(refine="wear"))
    row = family_run(MEMBERS["old-even-R80"], 3000, 0, N_FRAMES, config=config)
    fails, _ = fails_of(row, has_fb=False)
    assert fails != ""
    assert "ty-hf" in fails.split(",") or "refused" in fails.split(",")
    assert np.isnan(row["ty_coverage"])     # and it states no uncertainty to cover its error


def test_seven_difference_terms_meet_the_pose_target_on_narrow_unequal_wear():
    """``grid_difference_terms = 7`` (not the default: docs/accuracy.md, round 5) holds the rails'
    shape difference with seven terms, and the narrow, unequal peak's misfit no longer reaches the
    offset: pose p99 8.6 um here (100 frames) against 12.3 with the default."""
    config = PipelineConfig(registration=RegistrationConfig(grid_difference_terms=7))
    row = family_run(MEMBERS["narrow-unequal-R45"], 3000, 0, N_FRAMES, config=config)
    fails, _ = fails_of(row, has_fb=False)
    assert fails == "", row
    assert row["pose_p99_um"] <= 10.0
