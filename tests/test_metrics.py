"""The shared pose-error metric."""
import numpy as np
import pytest

from analytics.metrics import pose_errors


def test_pose_errors_by_hand():
    off, roll, pose = pose_errors([0.001, 0.0, np.nan], [0.003, 1.0, 0.0], [0.004, 1.0, 0.0],
                                  [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0])
    assert np.allclose(off[:2], [5.0, 0.0]) and np.allclose(roll[:2], [1.0, 0.0])
    assert np.allclose(pose[:2], [5.0 + 40.0, 0.0])   # 40 mm x 1 mrad = 40 um
    assert np.isnan(pose[2])
    _, _, pose20 = pose_errors([0.001], [0.0], [0.0], [0.0], [0.0], [0.0], lever_mm=20.0)
    assert np.allclose(pose20, [20.0])


def test_pose_errors_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"\(F,\)"):
        pose_errors(np.zeros(3), np.zeros(3), np.zeros(2), np.zeros(3), np.zeros(3), np.zeros(3))
