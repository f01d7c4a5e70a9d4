"""A figure like the paper's Fig. 5: each controller's achievable accelerations with the reference on them.

Each sample is drawn as the demand it puts on the set, a + D v / m (the reference acceleration plus the drag
it must overcome), so one set serves every sample. Two views per mission, LMPC left, NMPC right:

* the horizontal plane: the set's section at a_z = 0 (hover) and the demand's horizontal components,
  coloured by their 3-D feasibility;
* the meridian half-plane (distance from the vertical axis, vertical): both sets are solids of revolution
  about that axis, so this section shows them exactly and distances in it are 3-D distances. The red line
  joins the worst sample p* to its nearest boundary point q*: the feasibility margin of eq. 15.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.patches import Annulus, Circle

from companion.model.vehicle_model import VehicleModel
from companion.recipe.achievable import drag_shift
from companion.recipe.recipe import Decision
from mpcflight.analysis.plots import subplots

_COLOURS = {"lmpc": "tab:orange", "nmpc": "tab:blue"}


def _scatter(ax: Any, x: np.ndarray, y: np.ndarray, inside: np.ndarray) -> None:
    ax.scatter(x[inside], y[inside], s=3, color="tab:green", label="reference (inside)")
    if np.any(~inside):
        ax.scatter(x[~inside], y[~inside], s=3, color="tab:red", label="reference (outside)")


def write_figure(plans: Sequence[tuple[str, Decision, VehicleModel]], path: str | Path) -> Path:
    """Two rows per mission (horizontal, meridian), LMPC left and NMPC right; format from the suffix."""
    out = Path(path)
    if not plans:
        raise ValueError("write_figure: nothing to plot")
    fig, axes = subplots(2 * len(plans), 2, figsize=(10.0, 8.4 * len(plans)), squeeze=False)
    for row, (name, decision, model) in enumerate(plans):
        ref = decision.reference
        shift = drag_shift(model, ref.vel_enu_mps)
        demand = ref.acc_enu_mps2 - shift
        for col, kind in enumerate(("lmpc", "nmpc")):
            feasible = getattr(decision.sets, kind)
            m = decision.metrics[kind]
            inside = m.margin_m_mps2 >= 0.0
            colour = _COLOURS[kind]
            title = f"{name}: {kind.upper()}  PFM {100 * m.pfm:.1f} %  AF {100 * m.af:.1f} %"
            # horizontal plane, section at a_z = 0
            ax = axes[2 * row][col]
            r_in, r_out = feasible.horizontal_section(0.0)
            if r_out > 0.0:
                patch = Annulus((0.0, 0.0), r_out, r_out - r_in) if r_in > 0.0 else Circle((0.0, 0.0), r_out)
                patch.set(color=colour, alpha=0.25, label=f"{kind.upper()} achievable (a_z = 0)")
                ax.add_patch(patch)
            _scatter(ax, demand[:, 0], demand[:, 1], inside)
            span = 1.1 * max(r_out, float(np.max(np.abs(demand[:, :2]))))
            ax.set_xlim(-span, span)
            ax.set_ylim(-span, span)
            ax.set_aspect("equal")
            ax.set_title(title, fontsize=10)
            ax.set_xlabel("east a_x + D_x v_x / m (m/s²)")
            ax.set_ylabel("north a_y + D_y v_y / m (m/s²)")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
            # meridian half-plane: exact section, with the margin
            ax = axes[2 * row + 1][col]
            outline = feasible.meridian_outline()
            ax.fill(outline[:, 0], outline[:, 1], color=colour, alpha=0.25, ec=colour, lw=1.5,
                    label=f"{kind.upper()} achievable")
            r, z = feasible.meridian(demand)
            _scatter(ax, r, z, inside)
            k = m.worst_index
            pr, pz = feasible.meridian(demand[k])
            qr, qz = feasible.meridian(m.worst_boundary_enu_mps2 - shift[k])
            ax.plot([pr[0], qr[0]], [pz[0], qz[0]], color="red", lw=2.0, label=f"FM {m.fm_mps2:+.2f} m/s²")
            ax.set_xlim(0.0, 1.05 * max(float(np.max(r)), float(np.max(outline[:, 0]))))
            ax.set_title(f"{name}: {kind.upper()} meridian section", fontsize=10)
            ax.set_xlabel("horizontal |a_xy + D v_xy / m| (m/s²)")
            ax.set_ylabel("vertical a_z + D_z v_z / m (m/s²)")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    return out
