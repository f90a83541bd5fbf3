"""Quality gates: the checks that keep a starved field or an empty fit from ending "done".

A field that the wall-clock cap stopped far short of its step budget, that stays foggy, or whose
held-out views it cannot render, gives a fit that finds nothing, or phantoms; so does a fit
that explains none of what the field holds. Each gate is a field or fit option (0 or 1 turns it
off); a failed gate raises :class:`~fitngp.errors.QualityGateFailed`, which the cell turns into
a failed job (exit 1, a banner in the UI) with the gate's name and what to try.
"""

from __future__ import annotations

from typing import Any

from fitngp.errors import QualityGateFailed
from fitngp.fitting.config import FieldConfig, FitConfig


def field_gate_failures(report: dict[str, Any], cfg: FieldConfig) -> list[tuple[str, str, str]]:
    """``(gate option, what failed, what to try)`` for each field gate that ``report`` (the
    trainer's ``report.json``) fails; empty when all pass."""
    out = []
    steps = int(report.get("steps") or 0)
    if cfg.gate_min_step_fraction > 0 and steps < cfg.gate_min_step_fraction * cfg.max_steps:
        capped = report.get("stopped_by") == "time_cap"
        out.append(("field.gate_min_step_fraction",
                    f"the field reached {steps} of its {cfg.max_steps} steps"
                    + (f" before the wall-clock cap of {cfg.budget_s:g} s" if capped else ""),
                    "the machine is busy or slow: stop the other work, or raise field.budget_s "
                    "(fitngp run --budget SECONDS), or lower field.max_steps"))
    psnr = report.get("held_out_psnr")
    if cfg.gate_min_psnr_db > 0 and isinstance(psnr, (int, float)) and psnr < cfg.gate_min_psnr_db:
        out.append(("field.gate_min_psnr_db",
                    f"held-out PSNR {psnr:.1f} dB is below {cfg.gate_min_psnr_db:g} dB",
                    "check the camera poses (calibration.hand_eye_file), the lighting and the exposure; "
                    "then resume, or rescan"))
    occ = report.get("occupied_fraction")
    if cfg.gate_max_occupied < 1 and isinstance(occ, (int, float)) and occ > cfg.gate_max_occupied:
        out.append(("field.gate_max_occupied",
                    f"{100 * occ:.0f}% of the field's box is still occupied (fog; at most "
                    f"{100 * cfg.gate_max_occupied:.0f}%)",
                    "more steps (field.max_steps) or better camera poses; a scene far larger than the box "
                    "needs a larger field.half_extent_xy / field.height"))
    return out


def fit_gate_failures(n_results: int, n_proposals: int, n_unexplained: int, cfg: FitConfig
                      ) -> list[tuple[str, str, str]]:
    """Like :func:`field_gate_failures`, for the fit: how many objects it found and how much of
    what the field holds they explain."""
    out = []
    if cfg.gate_min_objects > 0 and n_results < cfg.gate_min_objects:
        out.append(("fit.gate_min_objects",
                    f"{n_results} objects fitted at {n_proposals} proposals (at least {cfg.gate_min_objects} wanted)",
                    "no proposals: check the field (report.md) and the search box; proposals but no fit: "
                    "check the catalogue (objects.catalogue: units, the right models)"))
    if cfg.gate_min_explained > 0 and n_proposals:
        explained = 1.0 - n_unexplained / n_proposals
        if explained < cfg.gate_min_explained:
            out.append(("fit.gate_min_explained",
                        f"the fitted objects explain {100 * explained:.0f}% of {n_proposals} proposals "
                        f"(at least {100 * cfg.gate_min_explained:.0f}% wanted)",
                        "parts on the table that are not in the catalogue, or a wrong catalogue"))
    return out


def raise_on(failures: list[tuple[str, str, str]], stage: str) -> None:
    """Raise :class:`QualityGateFailed` for the first failure, naming all of them."""
    if not failures:
        return
    gate, what, hint = failures[0]
    more = "; ".join(f"{w} ({g})" for g, w, _ in failures[1:])
    raise QualityGateFailed(f"quality gate {gate}: {what}" + (f"; also {more}" if more else ""), gate,
                            f"{hint}. The {stage}'s results are kept in the run folder")
