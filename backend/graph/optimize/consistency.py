"""chi2 tests of an estimate: of the whole graph (`inconsistent`, the trigger of the Cauchy
restart) and of one loop (`loop_chi2` against `loop_threshold`, the PCM residual rounds and
GNC's inlier threshold)."""

from __future__ import annotations

import numpy as np

from backend.graph.chi2 import chi2_isf, chi2_median
from backend.graph.optimize.records import OptimizeConfig
from backend.graph.posegraph import PoseGraph, edge_costs, tangent_dim

# An LM run whose cost after its first iteration is still this many times the threshold of
# the chi2 test (`inconsistent`'s `factor`) is taken to end in a local minimum that fails the
# test, and the Cauchy restart is tried at once instead of after the whole run. Chosen on
# synthetic graphs, LM from the chordal start (304 graphs: tests.test_graph_synthetic laps_2d
# seeds 0-7, noise 0.01-0.8, 2-8 laps; sphere_3d seeds 0-5, noise 0.01-0.1; the torus of
# backend.graph.outliers seeds 0-5): the 283 runs whose optimum passed the test were at most
# 2.4x the threshold after one iteration (torus seed 4), the 21 that failed it 1.7-64x. 10
# keeps a 4x margin above every run that passed, so a run that would pass is not cut short;
# only a start far from any consistent optimum is (shared graphs: MIT 193x, the others
# <= 0.2x).
# When the restart then fails the test too, the first run is finished and the lower wins, as
# without the shortcut.
STUCK_FACTOR = 10.0


def inconsistent(
    graph: PoseGraph, error: float, roots: np.ndarray | None = None, factor: float = 1.0
) -> bool:
    """The optimum fails the chi2 test of the whole graph: 2 x error above the 0.999 quantile
    of chi2(r), r = d (M - N + components) the redundancy. Then LM may have stopped in a
    local minimum (MIT: cost 385.1 from the chordal and the file starts; 20.6 exists).
    `roots`: `component_roots(graph)` when known (`FactorIndex.roots`). `factor`: the
    threshold times this (`STUCK_FACTOR`: a cost far above any consistent optimum's).

    The quantile is `backend.graph.chi2.chi2_isf` (scipy.stats.chi2.isf's value, without the
    import of scipy.stats). It lies above the mean r of chi2(r), so a chi2 at or below
    factor x r passes without it (and without importing scipy.special: a fifth of a second
    of a fresh `fabslam optimize`)."""
    from backend.graph.gtsam_convert import component_roots

    if roots is None:
        roots = component_roots(graph)
    d = tangent_dim(graph.dim)
    r = d * (graph.n_edges - graph.n_vertices + len(roots))
    if r <= 0 or 2.0 * error <= factor * r:
        return False
    return 2.0 * error > factor * chi2_isf(1e-3, r)


def loop_chi2(graph: PoseGraph, T_w_x: np.ndarray) -> np.ndarray:
    """(M,) chi2 of every edge's residual Log(Z^-1 T_a^-1 T_b) at the poses (N, 4, 4), with the
    exact logarithm (`edge_costs`: 2x gtsam's factor error). The first-order one (translation
    not mapped by V^-1) is off by orders of magnitude for a residual of a few tenths of a
    radian under a correlated information matrix: 2085 instead of 19.9 for MIT's loop 815."""
    return 2.0 * edge_costs(graph, T_w_x)


def loop_threshold(graph: PoseGraph, confidence: float) -> float:
    """chi2 threshold of the residual test of one loop: the quantile of chi2(d) at the
    family-wise level 1 - confidence over all L loops (Bonferroni: alpha / L each), so that
    on a graph without wrong loops all true loops pass together with probability `confidence`
    whatever the number of loops. The chi2 is that of the loop's own information: no number
    here depends on one graph's noise scale."""
    n_loops = max(int(graph.kind_mask("loop").sum()), 1)
    return chi2_isf((1.0 - confidence) / n_loops, tangent_dim(graph.dim))


def _gaussian_spread(graph: PoseGraph, config: OptimizeConfig) -> float:
    """How far above the median of L chi2(d) values the largest stays with probability
    `residual_confidence`: the family-wise quantile over the median (13.3 for 785 loops in 2-D)."""
    d = tangent_dim(graph.dim)
    return loop_threshold(graph, config.pcm.residual_confidence) / chi2_median(d)
