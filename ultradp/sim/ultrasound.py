"""The ultrasound observation. Until the B-mode simulator lands (the anatomy issue), the image
is a placeholder that shows only what the tissue model knows: which array elements couple
acoustically. Coupled columns are bright, decaying with depth; uncoupled columns are black."""

from __future__ import annotations

import numpy as np

from ultradp.sim.tissue import ContactState

IMAGE_SIZE = (128, 128)  # rows (depth), columns (array, column 0 at the −y edge)


def placeholder_image(contact: ContactState, size: tuple[int, int] = IMAGE_SIZE) -> np.ndarray:
    """A (rows × columns) float32 image in [0, 1] from the per-element acoustic coupling."""
    rows, cols = size
    coupling = np.interp(np.linspace(0, len(contact.element_coupling) - 1, cols),
                         np.arange(len(contact.element_coupling)), contact.element_coupling)  # fmt: skip
    depth_gain = np.exp(-np.arange(rows) / (0.6 * rows))
    return (depth_gain[:, None] * coupling[None, :]).astype(np.float32)
