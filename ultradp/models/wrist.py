"""The pretrained wrist RGB-D trunk that UltraDP and BC keep frozen (docs/policy.md, decision 59).

``weights/wrist.pt`` holds one :class:`~ultradp.models.resnet.ResNet18Trunk` (4 channels in)
taken whole from a policy that trained its wrist encoder end to end on the demonstrations
(``ultradp wrist-trunk --from CHECKPOINT``): the fp16 weights as that checkpoint stored them, the
image side it was trained at, and where it came from. A recipe with ``net.freeze_rgbd`` loads it
into its encoder and never updates it, so training caches its maps once per frame and crop; the
policy checkpoint keeps its own copy and names it by :func:`trunk_sha256`.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import torch

from ultradp.documents import file_sha256
from ultradp.models.checkpoints import POLICY_FORMAT, read_checkpoint, write_checkpoint
from ultradp.models.resnet import ResNet18Trunk

WRIST_WEIGHTS = Path(__file__).parent / "weights" / "wrist.pt"
WRIST_FORMAT = "ultradp.wrist-trunk/1"
PREFIX = "encoder.rgbd_trunk."  # the trunk's keys in a policy's state dict


def trunk_sha256(state: dict[str, torch.Tensor]) -> str:
    """The sha256 of a trunk's weights as fp16 (keys without the policy's prefix)."""
    digest = hashlib.sha256()
    for key, value in sorted(state.items()):
        stored = value.detach().to(torch.float16) if value.is_floating_point() else value
        digest.update(key.encode())
        digest.update(stored.contiguous().cpu().numpy().tobytes())
    return digest.hexdigest()


def extract_wrist_trunk(policy_checkpoint: Path, out: Path = WRIST_WEIGHTS) -> Path:
    """Write the wrist trunk of a policy checkpoint (``ultradp.policy/1``) as a wrist-trunk file."""
    document = read_checkpoint(policy_checkpoint, POLICY_FORMAT, "policy")
    net = document["config"]["net"]
    if not net.get("use_rgbd", True):
        raise ValueError(f"{policy_checkpoint} has no wrist RGB-D encoder")
    state = {k[len(PREFIX) :]: v for k, v in document["state_dict"].items() if k.startswith(PREFIX)}
    source = file_sha256(policy_checkpoint)
    m = document["metadata"]
    return write_checkpoint(
        out,
        {
            "format": WRIST_FORMAT,
            "state_dict": state,
            "width": net["rgbd_width"],
            "rgbd_px": net["rgbd_px"],
            "sha256": trunk_sha256(state),
            "source": {
                "checkpoint": policy_checkpoint.name,
                "sha256": source,
                "recipe": document["config"]["name"],
                "trained_at": m.get("trained_at"),
                "commit": m.get("commit"),
                "epochs": len(m.get("history", [])),
                "dataset": document["config"]["dataset"],
            },
            "extracted_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        },
    )


def write_wrist_card(path: Path) -> Path:
    """``<path>.md``: what the trunk is, where it came from, how a recipe uses it."""
    document = read_checkpoint(path, WRIST_FORMAT, "wrist-trunk")
    src = document["source"]
    parameters = sum(v.numel() for v in document["state_dict"].values())
    lines = [
        "# Wrist RGB-D trunk — model card",
        "",
        "The wrist camera's image encoder that UltraDP and BC keep frozen (`ultradp.models.wrist`, docs/policy.md). "
        "Simulated images only.",
        "",
        "## Network",
        f"- ResNet-18 topology, base width {document['width']}, GroupNorm, 4 channels in (RGB in [0, 1], depth in m "
        f"/ 0.18, both 0 outside the depth mask), {document['rgbd_px']}×{document['rgbd_px']} px in; "
        f"{parameters:,} parameters, fp16.",
        f"- sha256 of its weights (what a policy checkpoint names): `{document['sha256']}`.",
        "",
        "## Origin",
        f"- The wrist trunk of `{src['checkpoint']}` (sha256 {src['sha256'][:12]}…), recipe `{src['recipe']}`, "
        f"which trained it end to end with the rest of the policy for {src['epochs']} epochs on `{src['dataset']}` "
        f"(trained {src['trained_at']} at commit `{src['commit']}`); taken whole, weights unchanged, "
        f"{document['extracted_at']}.",
        "- Made by `ultradp wrist-trunk --from CHECKPOINT` (CHECKPOINT: that file).",
        "",
        "## Use",
        "- A recipe with `net.freeze_rgbd` loads it and never updates it; training caches its maps for the centred "
        "crop and `rgbd_crops` random crops of every stored frame; at run time the policy computes the centred crop's.",
        "",
    ]
    card = path.with_suffix(".md")
    card.write_text("\n".join(lines))
    return card


def load_wrist_trunk(path: Path = WRIST_WEIGHTS) -> tuple[ResNet18Trunk, dict]:
    """The trunk (fp32, eval) and its document; a trunk whose weights are not the hash it
    carries is refused."""
    document = read_checkpoint(path, WRIST_FORMAT, "wrist-trunk")
    state = document["state_dict"]
    if trunk_sha256(state) != document["sha256"]:
        raise ValueError(f"{path}: the trunk's weights do not match its sha256")
    trunk = ResNet18Trunk(4, int(document["width"]))
    trunk.load_state_dict({k: v.float() for k, v in state.items()})
    return trunk.eval(), document
