"""Report views of the metrics document: self-contained HTML, Markdown summary, JUnit XML, gates."""

from __future__ import annotations

import base64
import html
import json
import math
from typing import Any
from xml.etree import ElementTree

from calibrefine_cli.match.evidence import LOW_CONFIDENCE

# gated metric -> (comparison the value must pass, unit): AED/RMSE are upper bounds, the confidence a lower one
GATES: dict[str, tuple[str, str]] = {
    "aed_px": ("<=", " px"),
    "rmse_px": ("<=", " px"),
    "confidence": (">=", ""),
    "pairs": (">=", ""),
    "coverage": (">=", ""),
}


def _passes(value: float | None, comparison: str, bound: float) -> bool:
    """A missing or NaN value fails every gate."""
    if value is None or math.isnan(value):
        return False
    return value <= bound if comparison == "<=" else value >= bound


def reconverged(flag: dict[str, Any]) -> bool:
    """Whether a decalibration flag re-converged (None, or -1 in runs of older versions: not yet)."""
    frame = flag.get("reconverged_frame")
    return frame is not None and frame >= 0


def _value(metrics: dict[str, Any], name: str) -> float | None:
    value = metrics.get(name)
    return None if value is None else float(value)


def _number(value: Any, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{value:.{digits}f}"
    return str(value)


def gate_failures(metrics: dict[str, Any], bounds: dict[str, float | None]) -> list[str]:
    """One line per exceeded bound: metric, value, bound and the work dir."""
    failures = []
    for name, bound in bounds.items():
        if bound is None:
            continue
        comparison, _ = GATES[name]
        value = _value(metrics, name)
        if not _passes(value, comparison, bound):
            shown = "missing" if value is None else f"{value:.3f}"
            failures.append(f"{name} {shown} is not {comparison} {bound:g} ({metrics['work']})")
    return failures


def junit_xml(runs: list[dict[str, Any]], bounds: dict[str, float | None]) -> str:
    """JUnit XML: one testsuite per run, one testcase per gated metric (failure when it misses its bound)."""
    root = ElementTree.Element("testsuites", name="calibrefine")
    for metrics in runs:
        failures = 0
        suite = ElementTree.SubElement(root, "testsuite", name=metrics["work"], tests=str(len(GATES)))
        for name, (comparison, unit) in GATES.items():
            value = _value(metrics, name)
            shown = "missing" if value is None else f"{value:.6f}"
            case = ElementTree.SubElement(suite, "testcase", classname="calibrefine.calibration", name=name)
            bound = bounds.get(name)
            ElementTree.SubElement(
                case, "system-out"
            ).text = f"{name} = {shown}{unit} (stage {metrics['stage']})"
            if bound is not None and not _passes(value, comparison, bound):
                failures += 1
                failure = ElementTree.SubElement(
                    case, "failure", message=f"{name} {shown} is not {comparison} {bound:g}"
                )
                failure.text = f"{metrics['work']}: {name} {shown} is not {comparison} the bound {bound:g}"
        suite.set("failures", str(failures))
    ElementTree.indent(root)
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ElementTree.tostring(root, encoding="unicode") + "\n"


def _table(header: list[str], rows: list[list[Any]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_number(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _markdown_table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_number(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def stage_rows(metrics: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    header = [
        "stage",
        "AED px (own pairs)",
        "RMSE px (own pairs)",
        "pairs",
        "AED px (common pairs)",
        "RMSE px (common pairs)",
        "frames",
    ]
    rows = [
        [
            s["stage"],
            s["aed_px"],
            s["rmse_px"],
            s["pairs"],
            s["common_aed_px"],
            s["common_rmse_px"],
            s["frames"],
        ]
        for s in metrics["stages"]
    ]
    return header, rows


def evidence_rows(metrics: dict[str, Any]) -> tuple[list[str], list[list[Any]]] | None:
    """The evidence table (measure, value, term in [0, 1]); None for a run without evidence."""
    evidence = metrics.get("evidence")
    if not evidence:
        return None
    terms = evidence.get("terms", {})
    rows: list[list[Any]] = [["confidence (the weakest term)", evidence["confidence"], evidence["weakest"]]]
    margin = [evidence.get("support_advantage"), evidence.get("coverage_advantage")]
    rows.append(
        [
            "margin over the best distinct homography: support advantage per camera box / coverage advantage",
            "no distinct homography found" if margin[0] is None else f"{margin[0]:.2f} / {margin[1]:.2f}",
            terms.get("margin"),
        ]
    )
    for key, label in (
        ("explained_fraction", "share of camera boxes explained"),
        ("matches", "one-to-one matches"),
        ("spread", "spread when objects are resampled, px"),
    ):
        rows.append([label, evidence.get("spread_px" if key == "spread" else key), terms.get(key)])
    if "camera" in terms:
        rows.append(
            [
                "a camera looking at the ground makes H",
                evidence.get("camera_problem") or "yes",
                terms["camera"],
            ]
        )
    return ["measure", "value", "term"], rows


def low_confidence_warning(metrics: dict[str, Any]) -> str | None:
    """A sentence when the result's confidence is under LOW_CONFIDENCE (or missing), else None."""
    confidence = metrics.get("confidence")
    if confidence is None:
        return "This run carries no evidence measure (made by an older version); its confidence is unknown."
    if confidence < LOW_CONFIDENCE:
        weakest = (metrics.get("evidence") or {}).get("weakest", "")
        return (
            f"Low confidence ({confidence:.2f}, weakest: {weakest}): the detections support this H only weakly; "
            "check the overlays, or record more frames with more moving objects."
        )
    return None


def gate_dict(
    max_aed: float | None,
    max_rmse: float | None,
    min_confidence: float | None,
    min_pairs: int | None,
    min_coverage: float | None,
) -> dict[str, float | None]:
    """The bounds `gate_failures` and `junit_xml` check, by metric (None: no gate)."""
    return {
        "aed_px": max_aed,
        "rmse_px": max_rmse,
        "confidence": min_confidence,
        "pairs": None if min_pairs is None else float(min_pairs),
        "coverage": min_coverage,
    }


def refine_summary(summary: dict[str, Any]) -> tuple[list[str], list[str]]:
    """The lines `calib refine` prints for a `run_pipeline` summary: (results, warnings). A warning says when
    a later stage explained the frames worse than the chosen one, or when the confidence is low."""
    evidence = summary.get("evidence") or {}
    measured_on = (
        f" over the {summary['aed_pairs']} matched pairs it was estimated from"
        if summary.get("aed_pairs")
        else ""
    )
    confidence = (
        f", confidence {evidence['confidence']:.2f}" if evidence.get("confidence") is not None else ""
    )
    lines = [
        f"H ({summary['stage']}): AED {summary['aed_px']:.2f} px, RMSE {summary['rmse_px']:.2f} px"
        f"{measured_on} (in-sample, not accuracy){confidence}; "
        f"saved {summary['calibration_file']}"
    ]
    warnings = []
    scores = summary["stage_scores"]
    last = "attention" if "attention" in scores else "refine"
    if summary["stage"] != {"refine": "iterative"}.get(last, last):
        best = min(s["score_px"] for s in scores.values())
        warnings.append(
            f"note: the {last} stage explains the frames worse than the {summary['stage']} one "
            f"(score {scores[last]['score_px']:.2f} against the chosen {best:.2f} px, refine/choice.py), "
            "so the result is the earlier H"
        )
    site_model = summary.get("site_model") or {}
    if site_model and not site_model.get("used"):
        warnings.append(
            f"warning: the site model {site_model['model']} does not fit this bag ({site_model['reason']}); "
            "calibrated label-free instead (the camera may have moved, or the bag is of another site)"
        )
    if evidence.get("confidence") is not None and evidence["confidence"] < LOW_CONFIDENCE:
        warnings.append(
            f"warning: low confidence {evidence['confidence']:.2f} (weakest: {evidence.get('weakest', '?')}): "
            "the detections support this H only weakly; check its overlay (calib report) or record more frames "
            "with more moving objects"
        )
    clock = clock_warning(summary.get("clock_offset"))
    if clock:
        warnings.append(f"warning: {clock[0].lower()}{clock[1:]}")
    truth = summary.get("truth")
    if truth:
        parts = [
            f"{name} {values['aed_px']:.2f}" for name, values in truth.items() if isinstance(values, dict)
        ]
        lines.append("truth-pair AED px: " + ", ".join(parts))
    return lines, warnings


def clock_warning(clock: dict[str, Any] | None) -> str | None:
    """A sentence when the moving matches say the image stamps are off (refine/clock.py), with the fix."""
    if not clock or not clock.get("significant"):
        return None
    offset_ms = 1000 * clock["offset_s"]
    said = (
        f"The image stamps look {abs(offset_ms):.0f} ms {'late' if offset_ms < 0 else 'early'} against the LiDAR "
        f"clock (+- {1000 * clock['standard_error_s']:.0f} ms, from {clock['moving_pairs']} matches of moving "
        f"objects, median {clock['median_speed_mps']:.1f} m/s), which misplaces moving objects and hides in the AED"
    )
    if clock.get("confirmed", True):  # metrics before 0.3.11 hold no `confirmed`
        return f"{said}; rerun with --time-offset {clock['suggested_time_offset_s']:g}."
    return (
        f"{said}. Fitted beside a lead of the boxes along the traffic (a low camera sees a vehicle's near end "
        f"larger), it reads {1000 * clock['offset_with_lead_s']:.0f} +- "
        f"{1000 * clock['standard_error_with_lead_s']:.0f} ms, so this may be the boxes, not the clock: check the "
        f"camera's stamps, or compare a rerun with --time-offset {clock['suggested_time_offset_s']:g}."
    )


def stage_warning(metrics: dict[str, Any]) -> str | None:
    """A sentence when the result is not the last stage that ran (a later stage explained the frames worse)."""
    stages = [row["stage"] for row in metrics.get("stages") or []]
    if not stages or metrics.get("stage") == stages[-1]:
        return None
    return (
        f"The {stages[-1]} stage explains the frames worse than the {metrics.get('stage')} stage (stage table: "
        f"score_px), so the result is the {metrics.get('stage')} H."
    )


def truth_rows(metrics: dict[str, Any]) -> tuple[list[str], list[list[Any]]] | None:
    truth = metrics.get("truth")
    if not truth:
        return None
    names = {
        "coarse": "Coarse",
        "iterative": "Iterative",
        "attention": "Attention (global H*)",
        "attention_framewise": "Attention (frame-wise H*)",
        "floor": "Floor: H fitted to the true pairs",
        "ground_plane_H_gt": "True ground-plane H",
    }
    rows = [[names.get(k, k), v["aed_px"], v["rmse_px"]] for k, v in truth.items() if isinstance(v, dict)]
    return ["H", "AED px on true pairs", "RMSE px on true pairs"], rows


STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2rem auto;max-width:1100px;color:#222;line-height:1.45;padding:0 1rem}
h1{font-size:1.6rem;margin-bottom:.2rem}h2{font-size:1.2rem;border-bottom:1px solid #ddd;padding-bottom:.2rem;margin-top:2rem}
.warning{background:#fff4e5;border-left:4px solid #e8a33d;padding:.6rem .9rem}.sub{color:#666;margin-top:0}table{border-collapse:collapse;margin:.6rem 0;font-size:.92rem}
th,td{border:1px solid #ddd;padding:.3rem .6rem;text-align:right}th{background:#f3f5f8}td:first-child,th:first-child{text-align:left}
.cards{display:flex;gap:1rem;flex-wrap:wrap}.card{border:1px solid #ddd;border-radius:8px;padding:.7rem 1rem;min-width:10rem}
.card b{display:block;font-size:1.5rem}img{max-width:100%;border:1px solid #eee;margin:.4rem 0}
pre{background:#f6f8fa;padding:.7rem;overflow-x:auto;font-size:.82rem}.note{color:#555;font-size:.9rem}
"""


def _matrix(rows: list[list[float]]) -> str:
    return "\n".join("[" + ", ".join(f"{v:14.6g}" for v in row) + "]" for row in rows)


def _vector(values: list[float]) -> str:
    return "(" + ", ".join(f"{v:.6f}" for v in values) + ")"


def _image(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _html_summary(metrics: dict[str, Any]) -> list[str]:
    """The cards, the stage table, the warning box, the evidence and the truth tables."""
    parts: list[str] = []
    truth = metrics.get("truth") or {}
    cards = [
        ("final stage", metrics["stage"]),
        ("AED", f"{metrics['aed_px']:.2f} px"),
        ("RMSE", f"{metrics['rmse_px']:.2f} px"),
    ]
    final_key = {"Attention": "attention", "Iterative": "iterative", "Coarse": "coarse"}[metrics["stage"]]
    if truth.get(final_key):
        cards.append(("truth-pair AED", f"{truth[final_key]['aed_px']:.2f} px"))
    parts.append(
        "<div class='cards'>"
        + "".join(f"<div class='card'>{html.escape(k)}<b>{html.escape(v)}</b></div>" for k, v in cards)
        + "</div>"
    )
    parts.append(
        "<h2>Stages</h2><p class='note'>AED and RMSE as the paper defines them (mean and root-mean-square Euclidean"
        " distance, pixels). <i>Own pairs</i>: the pairs each stage fitted; <i>common pairs</i>: every stage's H on the"
        " iterative stage's accumulated matches, so the rows compare.</p>"
    )
    parts.append(_table(*stage_rows(metrics)))
    for warning in (
        stage_warning(metrics),
        low_confidence_warning(metrics),
        clock_warning(metrics.get("clock_offset")),
    ):
        if warning:
            parts.append(f"<p class='warning'>{html.escape(warning)}</p>")
    rows_e = evidence_rows(metrics)
    if rows_e:
        parts.append(
            "<h2>Evidence</h2><p class='note'>How strongly the detections single out this H, without ground truth"
            " (docs/short_captures.md): each measure maps to a term in [0, 1]; the confidence is the weakest.</p>"
            + _table(*rows_e)
        )
    rows = truth_rows(metrics)
    if rows:
        parts.append(
            "<h2>Against ground truth</h2><p class='note'>"
            + html.escape(str(truth.get("definition", "")))
            + f" ({truth.get('pairs')} pairs).</p>"
            + _table(*rows)
        )
    return parts


def _html_figures(metrics: dict[str, Any], figures: dict[str, bytes]) -> list[str]:
    """The overlays, trajectories, error distributions and the refinement's evolution."""
    parts: list[str] = []
    parts.append(
        "<h2>Overlays</h2><p class='note'>LiDAR points projected with the final H, colored by range; green circles:"
        " camera box centers; red crosses: LiDAR object centers projected with H.</p>"
    )
    parts += [_image(png, name) for name, png in figures.items() if name.startswith("overlay")]
    if "cloud_overlay" in figures:
        parts.append(
            "<h2>Whole cloud with K and the extrinsic</h2><p class='note'>Left: every LiDAR point in front of the"
            " camera through K and T_camera_lidar (poles and vehicles land on themselves when the extrinsic holds);"
            " right: what the ground-plane H can map, the points near the ground.</p>"
            + _image(figures["cloud_overlay"], "cloud_overlay")
        )
    if "trajectories" in figures:
        parts.append("<h2>Trajectory image</h2>" + _image(figures["trajectories"], "trajectories"))
    if "error_timeline" in figures:
        parts.append("<h2>Per-frame error</h2>" + _image(figures["error_timeline"], "error_timeline"))
    if "birds_eye" in figures:
        parts.append("<h2>Bird's-eye view of the pairs</h2>" + _image(figures["birds_eye"], "birds_eye"))
    parts.append("<h2>Error distributions</h2>")
    parts += [_image(figures[name], name) for name in ("errors_common", "errors_truth") if name in figures]
    parts.append("<h2>Iterative refinement evolution</h2>")
    if "evolution" in figures:
        parts.append(_image(figures["evolution"], "evolution"))
    else:
        interval = ((metrics.get("configuration") or {}).get("refine") or {}).get("interval_frames")
        parts.append(
            f"<p>No recalibration interval completed: the bag has {metrics['frames']} frames and the interval is"
            f" {interval} frames (--interval).</p>"
        )
    return parts


def flag_source(flag: dict[str, Any]) -> str:
    """What raised a decalibration flag, in words: the image moving against its first frame, or the residuals."""
    if flag.get("source") == "image":
        shift = flag.get("shift_px") or [0.0, 0.0]
        return f"the image, moved by ({shift[0]:+.1f}, {shift[1]:+.1f}) px"
    return "the match residuals"


def _html_monitor(metrics: dict[str, Any], figures: dict[str, bytes]) -> list[str]:
    """The decalibration monitor's flags, its plot and the dismissed flags."""
    parts: list[str] = []
    flags = metrics.get("decalibration_flags") or []
    parts.append("<h2>Decalibration monitor</h2>")
    if flags:
        parts.append(
            _table(
                ["flagged at frame", "seen in", "re-calibrated at frame", "re-converged at frame"],
                [
                    [
                        f["flagged_frame"],
                        flag_source(f),
                        f.get("recalibrated_frame", "-"),
                        f["reconverged_frame"] if reconverged(f) else "not yet",
                    ]
                    for f in flags
                ],
            )
        )
        if "monitor" in figures:
            parts.append(_image(figures["monitor"], "monitor"))
    else:
        parts.append("<p>No decalibration was flagged.</p>")
    dismissed = metrics.get("dismissed_flags") or []
    if dismissed:
        parts.append(
            "<p class='note'>Dismissed as false alarms (the matrix before the flag still explained the later frames best): "
            + ", ".join(
                f"frame {f['flagged_frame']} (verified at {f.get('verified_frame')})" for f in dismissed
            )
            + ".</p>"
        )
    return parts


def _html_matcher(metrics: dict[str, Any], figures: dict[str, bytes]) -> list[str]:
    """The matcher's source and scores, and the timing profile."""
    parts: list[str] = []
    matcher = metrics.get("matcher") or {}
    if matcher:
        parts.append("<h2>Matcher (Common Feature Discriminator)</h2>")
        rows_m = [
            ["source", matcher.get("source")],
            ["matches", matcher.get("matches")],
            ["frames with matches", matcher.get("frames_with_matches")],
        ]
        for key, value in (matcher.get("validation_on_training_labels") or {}).items():
            rows_m.append([f"validation {key} (on its training labels)", value])
        for key, value in (matcher.get("against_truth") or {}).items():
            rows_m.append([f"against truth: {key}", value])
        parts.append(_table(["metric", "value"], rows_m))
    if metrics.get("timings"):
        parts.append("<h2>Timing profile</h2>")
        parts.append(
            _table(
                ["stage", "seconds", "ms per frame"],
                [[k, v["seconds"], v["ms_per_frame"]] for k, v in metrics["timings"].items()],
            )
        )
        if "timing" in figures:
            parts.append(_image(figures["timing"], "timing"))
    return parts


def _stated_uncertainty(extrinsic: dict[str, Any]) -> str:
    """The extrinsic's stated uncertainty in words: "0.050 m, 0.12 deg" or "not measured"."""
    uncertainty = extrinsic.get("uncertainty") or {}
    if uncertainty.get("translation_m") is None or uncertainty.get("rotation_deg") is None:
        return "not measured"
    return f"{uncertainty['translation_m']:.3f} m, {uncertainty['rotation_deg']:.2f} deg"


def _html_exports(metrics: dict[str, Any], exports: dict[str, Any]) -> list[str]:
    """H, the 6-DoF extrinsic and its ROS forms, the files and the configuration."""
    parts: list[str] = []
    parts.append("<h2>Exports</h2>")
    parts.append(
        "<p>H maps LiDAR ground-plane points (x, y, 1) in metres to pixels (u, v, 1):</p><pre>"
        + html.escape(_matrix(metrics["H_pixel_from_lidar_ground"]))
        + "</pre>"
    )
    extrinsic = exports.get("extrinsic")
    if extrinsic:
        parts.append(
            f"<p>6-DoF extrinsic with K from {html.escape(extrinsic['intrinsics_from'])}: "
            f"{html.escape(extrinsic['method'])}. Uncertainty: {_stated_uncertainty(extrinsic)}. "
            f"{html.escape(extrinsic['conventions'])}</p>"
        )
        parts.append(
            "<pre>T_camera_lidar =\n"
            + html.escape(_matrix(extrinsic["T_camera_lidar"]))
            + f"\ntranslation xyz [m] = {_vector(extrinsic['translation_xyz_m'])}\nquaternion xyzw = {_vector(extrinsic['quaternion_xyzw'])}</pre>"
        )
        parts.append(
            "<pre>"
            + html.escape(extrinsic["static_transform_publisher"])
            + "</pre><pre>"
            + html.escape(extrinsic["urdf_joint"])
            + "</pre>"
        )
    else:
        parts.append(
            "<p>No intrinsics (no CameraInfo topic in the bag, no --camera-info file): the 6-DoF extrinsic is not exported.</p>"
        )
    parts.append("<p>Files: " + ", ".join(html.escape(f) for f in exports.get("files", [])) + "</p>")
    parts.append(
        "<h2>Configuration</h2><pre>"
        + html.escape(json.dumps(metrics.get("configuration"), indent=1))
        + "</pre>"
    )
    return parts


def render_html(metrics: dict[str, Any], figures: dict[str, bytes], exports: dict[str, Any]) -> str:
    """The self-contained report (every image embedded as a data URI)."""
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>calibrefine report</title><style>{STYLE}</style></head><body>"
    ]
    parts.append("<h1>LiDAR-camera calibration report</h1>")
    parts.append(
        f"<p class='sub'>{html.escape(str(metrics.get('bag') or metrics['work']))} &middot; calibrefine {html.escape(metrics['tool_version'])}"
        f" &middot; {metrics['frames']} frames &middot; {metrics['image_width']}x{metrics['image_height']} px</p>"
    )
    parts += _html_summary(metrics)
    parts += _html_figures(metrics, figures)
    parts += _html_monitor(metrics, figures)
    parts += _html_matcher(metrics, figures)
    parts += _html_exports(metrics, exports)
    parts.append("</body></html>")
    return "\n".join(parts)


def render_markdown(metrics: dict[str, Any], exports: dict[str, Any]) -> str:
    lines = [
        f"# Calibration report: {metrics.get('bag') or metrics['work']}",
        "",
        f"Final stage **{metrics['stage']}**: AED {metrics['aed_px']:.2f} px, RMSE {metrics['rmse_px']:.2f} px "
        f"({metrics['frames']} frames, calibrefine {metrics['tool_version']}).",
        "",
        _markdown_table(*stage_rows(metrics)),
        "",
    ]
    for warning in (
        stage_warning(metrics),
        low_confidence_warning(metrics),
        clock_warning(metrics.get("clock_offset")),
    ):
        if warning:
            lines += [f"> **Warning.** {warning}", ""]
    rows_e = evidence_rows(metrics)
    if rows_e:
        lines += ["Evidence (confidence = the weakest term):", "", _markdown_table(*rows_e), ""]
    rows = truth_rows(metrics)
    if rows:
        lines += [
            "Against ground truth (" + str((metrics.get("truth") or {}).get("definition", "")) + "):",
            "",
            _markdown_table(*rows),
            "",
        ]
    for flag in metrics.get("decalibration_flags") or []:
        lines.append(
            f"- decalibration flagged at frame {flag['flagged_frame']} ({flag_source(flag)}), "
            + (
                f"re-converged at {flag['reconverged_frame']}"
                if reconverged(flag)
                else "not re-converged yet"
            )
        )
    extrinsic = exports.get("extrinsic")
    if extrinsic:
        lines += ["", f"Extrinsic: {extrinsic['method']}; uncertainty {_stated_uncertainty(extrinsic)}."]
        if extrinsic.get("warning"):
            lines.append(f"**{extrinsic['warning']}**")
        lines += ["", "```", extrinsic["static_transform_publisher"], "```"]
    lines += ["", "Files: " + ", ".join(exports.get("files", [])), ""]
    return "\n".join(lines)
