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
GUARD = [("narrow-unequal-R45", 3000), ("old-even-R80", 3000), ("lean-R80", 3000), ("crowding-bands-R60", 3000),
         ("sim-model-fb", 600)]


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


def test_the_guard_fails_with_the_rails_difference_held_at_five_terms():
    """With the rails' shape difference held at pass 1's own five terms (``grid_difference_terms =
    0``, the default until 2026-12-25), the misfit of a narrow, unequal wear peak reaches the offset:
    pose p99 12.3 um here (100 frames; 13.8 um at 300) against 10 on clean rail edges, and the guard
    says so."""
    config = PipelineConfig(registration=RegistrationConfig(grid_difference_terms=0))
    row = family_run(MEMBERS["narrow-unequal-R45"], 3000, 0, N_FRAMES, config=config)
    fails, _ = fails_of(row, has_fb=False)
    assert "pose" in fails.split(","), row
