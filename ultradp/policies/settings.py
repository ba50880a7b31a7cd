"""The settings a policy spec may carry after its name (``ultradp:kappa=1.0``,
``vs:servo_gain=0.5``; :mod:`ultradp.policies.registry`), one model per kind of policy. They
import nothing but pydantic, so that a spec is validated where no policy is built (the
console's web process, :func:`ultradp.policies.registry.describe`).
"""

from __future__ import annotations

from typing import Annotated, Literal

from ultradp.documents import StrictModel, bounded
from ultradp.task import CONTACT_N


class BifurcationStopConfig(StrictModel):
    """The landmark network's bifurcation stop (:class:`ultradp.policies.stopping.BifurcationStop`),
    the same rule for every policy that ends its scan on it (the learned ones and VS)."""

    stop_probability: Annotated[float, bounded(0.0, 1.0, "", "bifurcation-in-view probability that counts")] = 0.5
    stop_offset_m: Annotated[float, bounded(-0.015, 0.015, "m", "regressed offset that counts (0.015: never)")] = 0.015
    stop_frames: Annotated[int, bounded(1, 50, "frames", "consecutive frames at the bifurcation that end the scan")] = 3
    min_scan_s: Annotated[float, bounded(0.0, 60.0, "s", "no stop before this long in contact")] = 2.0
    contact_n: Annotated[float, bounded(0.0, 5.0, "N", "F_z that starts the stop's time in contact")] = CONTACT_N


class InferenceConfig(BifurcationStopConfig):
    """How a trained policy runs (nothing here changes its weights)."""

    guidance: bool = True
    kappa: Annotated[float, bounded(0.0, 2.0, "", "fraction of Δy* guidance adds per executed chunk")] = 0.5
    inference_steps: Annotated[int, bounded(1, 100, "steps", "DDIM steps (None: the recipe's)")] | None = None
    n_exec: Annotated[int, bounded(1, 16, "steps", "actions executed per chunk (None: the recipe's)")] | None = None
    stop_rule: Literal["detector", "advance"] = "detector"  # ultradp.policies.stopping
    stop_motion_m: Annotated[float, bounded(0.0, 0.05, "m", "chunk advance (x, z) counted as still (advance)")] = 0.002
    stop_patience: Annotated[int, bounded(1, 20, "queries", "consecutive still chunks that end it (advance)")] = 3


class VSConfig(BifurcationStopConfig):
    """The model (calibrated), the scan's gains and its bifurcation stop (tuned)."""

    artery_angle_rad: Annotated[float, bounded(-0.6, 0.6, "rad", "ascent heading from the home probe +x")] = 0.0
    target_offset_x_m: Annotated[float, bounded(-0.05, 0.05, "m", "contact point from home, probe +x")] = 0.0
    target_offset_y_m: Annotated[float, bounded(-0.05, 0.05, "m", "contact point from home, probe +y")] = 0.0
    neck_length_m: Annotated[float, bounded(0.01, 0.15, "m", "ascent from contact to the neck's top (the end)")] = 0.05
    z_offset_m: Annotated[float, bounded(0.0, 0.1, "m", "descent from home to the skin")] = 0.03
    z_margin_m: Annotated[float, bounded(0.0, 0.1, "m", "extra descent allowed before giving up")] = 0.02
    force_n: Annotated[float, bounded(0.5, 8.0, "N", "contact force")] = 2.5
    contact_fraction: Annotated[float, bounded(0.3, 1.0, "", "F_z / force_n that ends the approach")] = 0.8
    settle_s: Annotated[float, bounded(0.0, 5.0, "s", "wait in contact before ascending")] = 1.0
    speed_m_s: Annotated[float, bounded(0.0005, 0.02, "m/s", "ascent speed")] = 0.003
    servo_gain: Annotated[float, bounded(0.0, 2.0, "", "fraction of Δy* added per chunk")] = 0.5
    horizon: Annotated[int, bounded(1, 64, "actions", "chunk length")] = 16
    n_exec: Annotated[int, bounded(1, 16, "actions", "actions the loop executes per chunk")] = 4
