"""`backend.graph.chi2`: the quantiles the graph tests use are scipy.stats.chi2's, bit for bit,
and using them does not import scipy.stats (its import alone cost ~1.5 s of CPU)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from backend.graph.chi2 import chi2_isf, chi2_median, chi2_ppf


@pytest.mark.parametrize("df", [1, 3, 6, 7, 12, 600, 11382])
@pytest.mark.parametrize("p", [1e-9, 1e-3, 0.05, 0.5, 0.9, 0.95, 0.99, 0.999999])
def test_the_same_values_as_scipy_stats(df: int, p: float) -> None:
    from scipy.stats import chi2

    assert chi2_ppf(p, df) == float(chi2.ppf(p, df))
    assert chi2_isf(p, df) == float(chi2.isf(p, df))
    assert chi2_median(df) == float(chi2.median(df))


def test_pcm_and_the_optimiser_do_not_import_scipy_stats() -> None:
    code = ("import sys, numpy as np\n"
            "from backend.graph.chi2 import chi2_ppf\n"
            "import backend.graph.pcm, backend.graph.sim3graph, backend.graph.optimize\n"
            "chi2_ppf(0.95, 6)\n"
            "print('scipy.stats' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
