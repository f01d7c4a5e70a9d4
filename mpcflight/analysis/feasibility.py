"""The mission's AF/PFM for ``analyze``: from the flight's own recipe decision, else the recipe on the mission.

Preference: the ``/companion/recipe`` decision the companion logged (what it actually judged in flight); else
companion.recipe evaluated on the mission file attached to the log (the same eq. 15-17, computed now). Values
are fractions (0.65 = 65 %), as companion.recipe gives them.
"""

from __future__ import annotations

import logging

from companion.mission.schema import MissionError, parse_mission
from companion.model.vehicle_model import load_vehicle_model
from companion.recipe.recipe import RecipeConfig, evaluate, mission_sets, reference_accelerations
from mpcflight.logread import LogError, read_attachments

__all__ = ["FEASIBILITY_KEYS", "mission_feasibility"]

_log = logging.getLogger(__name__)
FEASIBILITY_KEYS = ("af_lmpc", "pfm_lmpc", "af_nmpc", "pfm_nmpc")
MISSION_ATTACHMENT = "mission.yaml"


def mission_feasibility(log_path: str) -> tuple[dict[str, float], str]:
    """({af_lmpc, pfm_lmpc, af_nmpc, pfm_nmpc}, where from), or ({}, why not) when it cannot be had."""
    try:
        text = read_attachments(log_path, {MISSION_ATTACHMENT}).get(MISSION_ATTACHMENT)
    except LogError as exc:
        return {}, str(exc)
    if text is None:
        return {}, "the log has no mission.yaml attachment"
    try:
        mission = parse_mission(text.decode("utf-8", "replace"), f"{log_path}:{MISSION_ATTACHMENT}")
        model = load_vehicle_model(mission.vehicle_model_path())
        cfg = RecipeConfig()
        ref = reference_accelerations(mission.trajectory_obj(), dt_s=cfg.sample_dt_s, weighting=cfg.weighting)
        metrics = evaluate(mission_sets(mission, model, cfg), model, ref)
    except (MissionError, ValueError, OSError) as exc:
        _log.warning("AF/PFM of %s: %s", log_path, exc)
        return {}, f"the recipe could not evaluate the attached mission ({exc})"
    values = {f"{k}_{c}": float(getattr(metrics[c], k)) for c in ("lmpc", "nmpc") for k in ("af", "pfm")}
    return {k: values[k] for k in FEASIBILITY_KEYS}, "companion.recipe on the attached mission.yaml"
