"""Ground truth per frame (docs/evaluation.md): what the judge knows and no policy sees.

For the image plane (the probe's x = 0 plane) at one instant: whether the CCA is in the image
and where its centre is (column, and metres across and deep), the plane's position along the
CCA and so relative to the bifurcation, whether the image shows the bifurcation (the ICA and
ECA lumens apart), and the fraction of the array in contact.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from ultradp.geometry import rot_x
from ultradp.robot_description import TOOL
from ultradp.sim.anatomy import COMPRESSION_DEPTH_M, Anatomy, AnatomyMotion
from ultradp.sim.body import NeckSurface
from ultradp.sim.tissue import ContactState
from ultradp.sim.ultrasound import ARTERY

# OpenCV's own thread pool runs its calls in parallel and its threads then spin: a scan's one
# connected-components call per observation on a 128×128 map kept one busy on the other core
# (≈ 7 µs of CPU per 1 kHz step in a scratch comparison of a scan's process CPU time with its
# wall clock, taken from whatever else runs there). The project's images are small: sequential calls.
cv2.setNumThreads(1)

BIFURCATION_REGION_M = 0.010  # the CCA counts as "in the image" up to 10 mm past the bifurcation


@dataclass(frozen=True)
class FrameTruth:
    cca_in_image: bool
    cca_column: float  # image column of the CCA's centre (NaN when not in the image)
    cca_lateral_m: float  # along the probe's +y from the image centre
    cca_depth_m: float  # below the face, in the image
    plane_s_m: float  # the image plane's position along the CCA, from the clavicle
    bifurcation_offset_m: float  # plane_s_m − the bifurcation's
    bifurcation_in_view: bool  # two separate arterial lumens in the image
    contact_fraction: float

    def as_dict(self) -> dict:
        return asdict(self)


FIELDS = tuple(FrameTruth.__dataclass_fields__)


def frame_truth(
    anatomy: Anatomy,
    motion: AnatomyMotion,
    neck: NeckSurface,
    face_world: np.ndarray,
    contact: ContactState,
    t: float,
    labels: np.ndarray,
    config,
) -> FrameTruth:
    """The ground truth of one frame; ``config`` is the ultrasound's (image size, depth)."""
    face = np.linalg.inv(neck.world_from_subject) @ face_world
    angle = motion.head_angle(t) * min(max(face[0, 3] / neck.length_m, 0.0), 1.0)
    twist = rot_x(angle)
    start, direction = twist @ anatomy.cca_start, twist @ anatomy.cca_dir
    normal = face[:3, 0]
    along = direction @ normal
    s = float((face[:3, 3] - start) @ normal / along) if abs(along) > 1e-6 else float("nan")
    centre = start + s * direction - face[:3, 3]
    lateral, depth = float(centre @ face[:3, 1]), float(centre @ face[:3, 2])
    n = len(contact.element_indentation_m)
    element = int(np.clip((lateral + TOOL.face_length_m / 2) / TOOL.face_length_m * n, 0, n - 1))
    # Compression pushes the tissue under the face away from it: what lies at depth d below
    # the face appears at z with z = d + δ·exp(−z / D) (one fixed-point step suffices).
    depth += contact.element_indentation_m[element] * np.exp(-depth / COMPRESSION_DEPTH_M)
    spacing = TOOL.face_length_m / config.width_px
    column = (lateral + TOOL.face_length_m / 2) / spacing - 0.5
    inside = (
        np.isfinite(s)
        and s <= anatomy.bifurcation_s_m + BIFURCATION_REGION_M
        and 0.0 <= column <= config.width_px - 1
        and 0.0 < depth < config.depth_m
    )
    return FrameTruth(
        cca_in_image=bool(inside),
        cca_column=float(column) if inside else float("nan"),
        cca_lateral_m=lateral,
        cca_depth_m=depth,
        plane_s_m=s,
        bifurcation_offset_m=s - anatomy.bifurcation_s_m,
        bifurcation_in_view=arterial_lumens(labels) >= 2,
        contact_fraction=contact.contact_fraction,
    )


def arterial_lumens(labels: np.ndarray, min_pixels: int = 6) -> int:
    """How many separate arterial lumens (4-connected, ≥ ``min_pixels`` each) the tissue map
    shows. The areas come from counting each component's pixels: OpenCV's statistics pass
    (``connectedComponentsWithStats``) took several times the labelling's time on a 128 × 128 map."""
    count, components = cv2.connectedComponents((labels == ARTERY).view(np.uint8), connectivity=4)
    if count <= 1:
        return 0
    areas = np.bincount(components.ravel(), minlength=count)[1:]
    return int(np.count_nonzero(areas >= min_pixels))
