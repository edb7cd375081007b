"""The final H's evidence: the label-free search's H stays its rival wherever either of them matches."""

import numpy as np

from calibrefine_cli.config import Config
from calibrefine_cli.geometry.homography import project
from calibrefine_cli.match.bootstrap import gated_matches
from calibrefine_cli.refine.evidence import final_evidence
from tests.match.test_search import H_TRUE, sparse_scene


def test_an_h_that_agrees_with_the_search_only_on_its_own_few_matches_is_judged_against_it() -> None:
    # a wrong H that equals the true one at a ground point in view (20, 20) and drifts off away from it, the way a
    # coarse fit of one car's matches does: on its own matches the two agree, on the search's many they do not
    det = sparse_scene(H_TRUE, 60, seed=7)
    x0, y0, slope = 20.0, 20.0, 0.03
    drift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [slope, 0.0, 1.0 - slope * x0]])
    wrong = H_TRUE @ drift
    assert np.allclose(project(wrong, np.array([[x0, y0]])), project(H_TRUE, np.array([[x0, y0]])))
    gate = 40.0
    pairs = gated_matches(wrong, det, gate)
    evidence = final_evidence(det, wrong, pairs, Config(), 1.0, [H_TRUE])
    assert evidence.support_advantage is not None and evidence.support_advantage < 0
    assert evidence.confidence == 0.0  # refused: the search's H explains the detections far better
    right = final_evidence(det, H_TRUE, gated_matches(H_TRUE, det, gate), Config(), 1.0, [H_TRUE])
    assert right.confidence > 0.5  # the search's own H is no rival of itself
