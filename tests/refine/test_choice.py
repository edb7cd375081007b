"""The honest stage choice: the same score for every stage's H, and never a worse later stage."""

import numpy as np

from calibrefine_cli.refine.choice import choose_stage, score_stage
from tests.refine.test_iterative import H_TRUE, synthetic


def test_a_later_stage_that_explains_the_frames_worse_is_not_the_result() -> None:
    det = synthetic(60, np.random.default_rng(2))
    worse = np.array([[1.0, 0.0, 9.0], [0.0, 1.0, -6.0], [0.0, 0.0, 1.0]]) @ H_TRUE  # 11 px off everywhere
    frames = list(range(det.frames))
    scores = {
        "coarse": score_stage(H_TRUE, det, frames, 40.0, 40.0),
        "refine": score_stage(worse, det, frames, 40.0, 40.0),
    }
    assert scores["refine"].score_px > scores["coarse"].score_px
    assert choose_stage(scores, ["coarse", "refine"]) == "coarse"
    # and the better later stage is chosen; a tie goes to the later one
    assert (
        choose_stage({"coarse": scores["refine"], "refine": scores["coarse"]}, ["coarse", "refine"])
        == "refine"
    )
    assert (
        choose_stage({"coarse": scores["coarse"], "refine": scores["coarse"]}, ["coarse", "refine"])
        == "refine"
    )


def test_matching_fewer_boxes_does_not_score_better() -> None:
    """An H whose matches are few but tight (own-pair AED small) loses to one that explains every box."""
    det = synthetic(60, np.random.default_rng(3))
    frames = list(range(det.frames))
    shrunk = np.diag([0.6, 0.6, 1.0]) @ H_TRUE  # maps most objects far from their boxes; a few still match
    good, bad = score_stage(H_TRUE, det, frames, 40.0, 40.0), score_stage(shrunk, det, frames, 40.0, 40.0)
    assert bad.matched_boxes < 0.5 * good.matched_boxes
    assert bad.score_px > good.score_px and bad.coverage < good.coverage
    assert 0.7 < good.matched_share <= 1.0
