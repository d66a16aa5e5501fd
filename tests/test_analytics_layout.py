"""The numeric core's layout rules: small modules, kernels loaded only when needed, light imports."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _fresh(code: str) -> str:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()


def test_no_module_over_400_lines():
    long = {str(p.relative_to(ROOT)): n for p in (ROOT / "analytics").rglob("*.py")
            if (n := len(p.read_text().splitlines())) > 400}
    assert not long


@pytest.mark.parametrize("module", ["analytics.registration", "analytics.deviation", "analytics.profile",
                                    "analytics.wear", "analytics.zgrid", "analytics.limits", "analytics.metrics"])
def test_importing_a_public_module_loads_no_kernel_and_no_heavy_dependency(module):
    out = _fresh(f"import sys, {module}; "
                 "print(sorted(m for m in sys.modules if m in ('numba', 'scipy.stats', 'pandas', 'pingouin') "
                 "or m.startswith('analytics._kernels.') and m != 'analytics._kernels.layout'))")
    assert out == "[]"


def test_each_stage_loads_only_its_kernels():
    code = ("import sys, numpy as np\n"
            "from sensors.runformat import default_profile_path, load_profile\n"
            "from analytics.frames import pad_frames\n"
            "import analytics.deviation as D, analytics.registration as R\n"
            "prof = load_profile(default_profile_path())\n"
            "pts, _ = prof.sample(0.5)\n"
            "fr = pad_frames(np.zeros(len(pts), dtype=np.int64), pts, 1)\n"
            "k = lambda: sorted(m.rsplit('.', 1)[1] for m in sys.modules if m.startswith('analytics._kernels.'))\n"
            "reg = R.register_frames(fr, prof, R.RegistrationConfig(engine='numpy'))\n"
            "D.deviation_grid(fr, reg, prof, D.DeviationConfig(engine='numpy'))\n"
            "print('numba' in sys.modules, k())\n"
            "D.deviation_grid(fr, reg, prof)\n"
            "print(k())\n")
    numpy_engine, grid_only = _fresh(code).splitlines()
    assert numpy_engine == "False ['layout']"
    assert grid_only == "['contour', 'grid', 'layout']"
