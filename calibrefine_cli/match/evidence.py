"""Evidence that a homography is the calibration, readable without ground truth.

Four measures (five for the final H), each mapped to a term in [0, 1]; the confidence is the weakest term:
- margin: how much better H explains the detections than the best hypothesis of the label-free search that
  is distinct from H (moves the matched LiDAR points by more than the gate), by the better of two measures:
  - support advantage: the difference of their supports (`search.assignment_support`, a log-likelihood-like
    sum in which every unexplained box counts against) per camera box. A difference, not a ratio: boxes no
    hypothesis can explain (camera-only objects, false boxes) shift every support alike and cancel. It is
    blind to static clutter: a false box and a cluster that stand in one place count in every frame;
  - coverage advantage: the difference of their block coverages (matches per image block, at most 3 per
    block over all frames) as a share of H's. It is blind where few boxes fill few blocks (sparse frames),
    and sees through static clutter, which counts once.
  Each maps 0.15 -> 0.25, 0.45 or more -> 1 (no distinct alternative: 1). On a long capture a third measure can
  single H out:
  - sustained lead: H's support beats the alternative's in nearly every block of `BLOCK_FRAMES` consecutive
    frames (3 s at 10 Hz), while H covers at least as many blocks of the image. Where the many boxes that no
    hypothesis explains dilute both advantages (a busy intersection: 25-28 objects at 1080p left the right H
    0.11-0.13 per camera box ahead of rivals 7-290x the floor, and the run was refused), a lead that holds
    in every part of the capture is the evidence: a one-sided Wilcoxon signed-rank test over the blocks' support
    differences, p = 0.01 -> 0.5 and 0.001 -> 1 (at least 7 blocks, 21 s, can reach 0.01; a short capture is
    judged by the two advantages alone). Ranks, not signs: a block the rival wins by a fraction of what H leads
    by in the others is a near tie, not the rival's win a sign test counts it as (a 29-object site, 0.5 deg bump
    benchmark seed 917: the right H led a rival 16x the floor in 9 of 10 blocks by 72-196 each and trailed it by
    7.6 in the first; sign test p = 0.011, nothing; signed ranks p = 0.002). A rival that wins one block by more
    than H leads any other still leaves p above 0.01 (p = 0.04 for 9 of 10). After a
    verified decalibration flag the blocks of the earlier segments count too, each under its own H (a segment
    of 150 frames alone is five blocks, too few, and a camera moved by a degree is not a rival hundreds of
    pixels away: the search's alternatives are constant matrices, which the earlier frames judge as well);
  Against each alternative the largest of these terms counts, and the margin is the smallest of those: the
  closest alternative decides (and its advantages and lead are the ones reported);
- explained fraction: the share of the camera boxes (in frames with LiDAR detections) that H matches one to
  one; 0.1 -> 0.25, 0.4 or more -> 1 (low limits: automatic detectors make many boxes no LiDAR object
  explains; on the README's sample the true H explains 22 % of them);
- matches: one-to-one matches; 10 -> 0.25, 40 or more -> 1;
- camera (the final H only): 0 where no camera looking at the ground makes H (`search.camera_problem`: with the
  principal point at the image center, no focal length maps the ground's axes to perpendicular directions of one
  length, or the camera it implies breaks the search's own loose `CameraLimits`), else 1. Wrong matches that
  a homography fits anyway (a short capture whose LiDAR tracks landed on other objects' boxes) can explain the
  detections as well as any rival and still make no camera; the search keeps only hypotheses a camera could make,
  and refinement can leave that set;
- spread: how far H moves (pixels, 90th percentile over bootstrap resamples of the objects, median over the
  matched points) when fitted again to resampled objects (the LiDAR tracks of its pairs, each with all its
  frames); 3.75 % of the image width -> 0.25, 0 -> 1. Objects, not frames: the frames of a short capture
  show the same few objects, so resampling frames hides that H rests on them (a 2 s capture 3x the floor moved
  0.09 % of the width under a frame bootstrap and 2.5 % under an object bootstrap; a 4 s one resting on two
  objects 0.15 % and 46 %; right results 0.05-0.4 % and 0.1-0.7 %).
A result below `min_confidence` (0.25 by default: any one measure at its limit) is refused, not reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibrefine_cli.errors import AmbiguousError, DegenerateError
from calibrefine_cli.match.search import Support

# below it a result is reported with a warning (`calib refine`, the report's warning box); below
# match.min_confidence it is refused
LOW_CONFIDENCE = 0.5
# the sustained-lead measure (module doc): frames per block (3 s at a 10 Hz LiDAR; a remainder joins the last block),
# and the signed-rank test's p-values that map to a term of 0.5 and of 1
BLOCK_FRAMES = 30
LEAD_P_HALF, LEAD_P_FULL = 0.01, 0.001


@dataclass(frozen=True)
class Evidence:
    confidence: float  # the weakest of the terms, in [0, 1]
    support_advantage: float | None  # per camera box; None: no distinct alternative was found
    coverage_advantage: float | None  # share of H's block coverage; None: no distinct alternative
    explained_fraction: float
    matches: int
    spread_px: float | None  # None: not measured (the label-free search's own check)
    frames: int  # frames with detections in both sensors
    camera_boxes: int
    terms: dict[str, float]
    # (blocks of BLOCK_FRAMES in which H's support leads the closest alternative's, blocks); None: no alternative
    lead_blocks: tuple[int, int] | None = None
    camera_problem: str | None = None  # why no camera makes H (`search.camera_problem`); None: one could

    def weakest(self) -> str:
        return min(self.terms, key=lambda k: self.terms[k])

    def reason(self) -> str:
        """What the weakest term says, in words."""
        weakest = self.weakest()
        if weakest == "margin":
            lead = (
                f", H's support ahead in {self.lead_blocks[0]} of {self.lead_blocks[1]} blocks of {BLOCK_FRAMES} frames"
                if self.lead_blocks is not None and self.lead_blocks[1] >= 2
                else ""
            )
            return (
                "two different homographies explain the detections almost equally well (support advantage "
                f"{self.support_advantage:.2f} per camera box, coverage advantage {self.coverage_advantage:.2f}"
                f"{lead})"
            )
        if weakest == "explained_fraction":
            return (
                f"the best homography explains only {100 * self.explained_fraction:.0f} % of the camera boxes"
            )
        if weakest == "matches":
            return f"the best homography matches only {self.matches} detections"
        if weakest == "camera":
            return f"no camera looking at the ground makes the best homography: {self.camera_problem}"
        if self.spread_px is not None and not np.isfinite(self.spread_px):
            return "too few distinct objects: H cannot be refitted from resamples of them (objects left out)"
        return f"H moves by {self.spread_px:.0f} px when objects are left out"

    def to_dict(self) -> dict[str, Any]:
        def rounded(value: float | None, digits: int) -> float | None:
            return None if value is None else round(value, digits)

        return {
            "confidence": round(self.confidence, 4),
            "support_advantage": rounded(self.support_advantage, 4),
            "coverage_advantage": rounded(self.coverage_advantage, 4),
            "explained_fraction": round(self.explained_fraction, 4),
            "matches": self.matches,
            "spread_px": rounded(self.spread_px, 2),
            "frames": self.frames,
            "camera_boxes": self.camera_boxes,
            "lead_blocks": list(self.lead_blocks) if self.lead_blocks is not None else None,
            "camera_problem": self.camera_problem,
            "terms": {k: round(v, 4) for k, v in self.terms.items()},
            "weakest": self.weakest(),
        }


def _ramp(value: float, zero: float, one: float) -> float:
    """Linear 0 at `zero` to 1 at `one`, clipped."""
    return float(np.clip((value - zero) / (one - zero), 0.0, 1.0))


def advantage_term(advantage: float | None) -> float:
    """0 at no advantage, 0.25 at 0.15, 1 at 0.45 or more; 1 without an alternative (None)."""
    if advantage is None:
        return 1.0
    if advantage >= 0.15:
        return 0.25 + 0.75 * _ramp(advantage, 0.15, 0.45)
    return 0.25 * _ramp(advantage, 0.0, 0.15)


def block_differences(own: Support, other: Support) -> np.ndarray:
    """(B,) `own`'s support minus `other`'s, summed over each block of BLOCK_FRAMES of the frames both scored, in
    order (a remainder joins the last block; fewer frames: no block)."""
    common, own_index, other_index = np.intersect1d(
        own.frame_scores[:, 0], other.frame_scores[:, 0], return_indices=True
    )
    blocks = len(common) // BLOCK_FRAMES
    if blocks == 0:
        return np.zeros(0)
    block = np.minimum(np.arange(len(common)) // BLOCK_FRAMES, blocks - 1)
    difference = own.frame_scores[own_index, 1] - other.frame_scores[other_index, 1]
    return np.bincount(block, difference, minlength=blocks)


def lead_term(differences: np.ndarray) -> float:
    """The sustained-lead term of the blocks' support differences (B,) (module doc): 0 above p = LEAD_P_HALF of a
    one-sided Wilcoxon signed-rank test (exact; blocks without a difference left out), 0.5 at it, 1 at LEAD_P_FULL
    or below."""
    from scipy.stats import wilcoxon

    nonzero = np.asarray(differences, float)
    nonzero = nonzero[nonzero != 0]
    if len(nonzero) == 0:
        return 0.0
    p = float(wilcoxon(nonzero, alternative="greater", method="exact").pvalue)
    if p > LEAD_P_HALF:
        return 0.0
    return 0.5 + 0.5 * _ramp(-math.log10(p), -math.log10(LEAD_P_HALF), -math.log10(LEAD_P_FULL))


def _alternative_margin(
    own: Support, other: Support, camera_boxes: int, earlier: np.ndarray | None = None
) -> tuple[float, float, float, tuple[int, int]]:
    """(Margin term, support advantage, coverage advantage, lead blocks) of H against one alternative; earlier:
    the block differences of the earlier segments' H against it (`combine`), pooled into the lead."""
    support = (own.score - other.score) / max(camera_boxes, 1)
    coverage = (own.coverage - other.coverage) / max(own.coverage, 1.0)
    differences = np.concatenate([block_differences(own, other), np.zeros(0) if earlier is None else earlier])
    # a lead where H also covers less of the image may be static clutter, which the support is blind to
    lead = lead_term(differences) if coverage >= 0 else 0.0
    wins = (int((differences > 0).sum()), len(differences))
    return max(advantage_term(support), advantage_term(coverage), lead), support, coverage, wins


def combine(
    own: Support,
    alternatives: list[Support],
    spread_px: float | None,
    image_width: int,
    frames: int,
    camera_boxes: int,
    earlier_leads: list[np.ndarray] | None = None,
    camera_checked: bool = False,
    camera_problem: str | None = None,
) -> Evidence:
    """The evidence terms and confidence of the supports of H and of its distinct alternatives (module doc).

    earlier_leads: per alternative, the block differences (`block_differences`) of the H of each earlier segment of
    the recording (the frames before a verified decalibration flag) against it on that segment's frames, pooled into
    the lead.
    camera_checked: whether H was checked against a camera (the camera term); camera_problem: what that found
    (`search.camera_problem`; None: a camera could make H)."""
    support_advantage = coverage_advantage = None
    lead: tuple[int, int] | None = None
    margin = advantage_term(None)
    if alternatives:
        # any measure may single H out against an alternative, each being blind where another sees (module doc),
        # and H must stand out against every one: the closest alternative decides (and is reported). One
        # alternative close in support and another close in coverage do not add up to a rival close in both
        margin, support_advantage, coverage_advantage, lead = min(
            (
                _alternative_margin(own, a, camera_boxes, earlier)
                for a, earlier in zip(
                    alternatives, earlier_leads or [np.zeros(0)] * len(alternatives), strict=True
                )
            ),
            key=lambda found: found[:3],
        )
    terms = {
        "margin": margin,
        "explained_fraction": _ramp(own.explained, 0.0, 0.4),
        "matches": _ramp(own.matches, 0.0, 40.0),
    }
    if spread_px is not None:
        limit = 0.05 * image_width
        terms["spread"] = _ramp(-spread_px, -limit, 0.0) if np.isfinite(spread_px) else 0.0
    if camera_checked:
        terms["camera"] = 0.0 if camera_problem else 1.0
    return Evidence(
        min(terms.values()),
        support_advantage,
        coverage_advantage,
        own.explained,
        own.matches,
        spread_px,
        frames,
        camera_boxes,
        terms,
        lead,
        camera_problem,
    )


def bootstrap_spread(
    H: np.ndarray,
    xy: np.ndarray,
    uv: np.ndarray,
    groups: np.ndarray,
    threshold_px: float,
    replicates: int = 20,
    seed: int = 0,
) -> float:
    """90th percentile over `replicates` bootstrap resamples of the groups (N,) (e.g. the object of each pair) of
    the median distance (pixels) by which the refit H moves the matched LiDAR points xy (N, 2) [m]; pairs uv
    (N, 2) px. inf when more than a fifth of the refits fail (too few groups to stand on their own)."""
    from calibrefine_cli.geometry.homography import fit_homography, project
    from calibrefine_cli.geometry.sampling import frame_resamples

    if len(np.unique(groups)) < 2:
        return float("inf")
    reference = project(H, xy)
    moves: list[float] = []
    failures = 0
    for rows in frame_resamples(groups, replicates, seed):
        try:
            refit = fit_homography(xy[rows], uv[rows], threshold_px).H
        except DegenerateError:
            failures += 1
            continue
        moved = np.linalg.norm(project(refit, xy) - reference, axis=1)
        moves.append(float(np.median(np.where(np.isfinite(moved), moved, np.inf))))
    if failures > replicates // 5 or not moves:
        return float("inf")
    return float(np.percentile(moves, 90))


AUTOMATIC_DETECTORS_ADVICE = (
    "; the automatic detectors learn the empty road from the bag itself, so a capture of a few seconds or of "
    "stopped traffic may need box files (calib detect --camera-detections FILE --lidar-detections FILE)"
)


def refuse_unless_confident(
    evidence: Evidence, min_confidence: float, automatic_detectors: bool = False
) -> None:
    """Raise AmbiguousError (exit 4) when the evidence is below `min_confidence`; with automatic detectors the
    line also says what they need."""
    if evidence.confidence < min_confidence:
        raise AmbiguousError(
            f"{evidence.frames} frames and {evidence.camera_boxes} camera boxes do not determine H: "
            f"{evidence.reason()} (confidence {evidence.confidence:.2f} < {min_confidence:.2f}); record more "
            "frames or more moving objects" + (AUTOMATIC_DETECTORS_ADVICE if automatic_detectors else "")
        )
