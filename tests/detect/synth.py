"""Detections made straight from a simulated episode's truth (no rendering): fast fixtures.

Every hand of :class:`~megovista_core.sim.episode.Episode` (the wearer's and the bystanders')
is projected into the MID camera and passed through the simulator's stand-in detector
(DESIGN 4.6 noise, outliers, misses, handedness flips) with every projectable joint taken as
visible. A bystander's hand can be moved, in the world, to touch the wearer's hand over a
time window, keeping its own orientation and its forearm pointing back to its owner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from megovista_core.detect.detections import FrameDetections, parse_hand
from megovista_core.sim.detections import DetectorModel, detect_hand
from megovista_core.sim.episode import Episode, SimConfig


@dataclass
class SynthEpisode:
    """Detections and truth of a rendered-free episode.

    Attributes:
        episode: the simulator's world.
        frames: detections per MID frame (no ownership).
        truth: per frame {hand name: (21, 3) MID-frame joints} of hands the detector saw.
        hands: per frame {hand name: (21, 3) MID-frame joints} of every hand.
        labels: per frame the hand name of each detection.
    """

    episode: Episode
    frames: list[FrameDetections]
    hands: list[dict[str, np.ndarray]]
    labels: list[list[str]]


def make_synth(cfg: SimConfig, touch: tuple[float, float] | None = None, touch_person: str = "bystander0",
               touch_side: str = "right", target_side: str = "left", seed: int = 0,
               det: DetectorModel = DetectorModel()) -> SynthEpisode:
    """Build detections from an episode's truth.

    Args:
        cfg: the episode (``bystanders`` ≥ 1 for touching).
        touch: (t0, t1) seconds: the bystander's hand is carried to the wearer's ``target_side``
            hand (blended in over 0.5 s at both ends; knuckles 4 cm apart) during this window.
        touch_person, touch_side: whose hand touches.
        target_side: which wearer hand is touched.
        seed: detector noise seed.
        det: the stand-in detector's error rates.
    """
    ep = Episode(cfg)
    model = ep.device.calibration.mid.model
    rng = np.random.default_rng([seed, 4242])
    states = ep.hand_states(ep.frame_times)
    frames, hands, labels = [], [], []
    for i, t in enumerate(ep.frame_times):
        cam_from_world = ep.world_from_cam(float(t), "mid").inverse()
        joints = {f"{p}_{s}": h.joints[i] for p, hs in states.items() for s, h in hs.items()}
        if touch is not None:
            t0, t1 = touch
            a = float(np.clip(min(t - t0, t1 - t) / 0.5, 0.0, 1.0))
            if a > 0:
                key = f"{touch_person}_{touch_side}"
                tgt = joints[f"wearer_{target_side}"]
                src = joints[key]
                # The bystander's knuckles 4 cm from the wearer's, on the bystander's side:
                # the two hands meet (fingers among fingers), each keeping its orientation.
                u = src[0] - tgt[0]
                u /= np.linalg.norm(u)
                joints[key] = src + a * (tgt[9] + 0.04 * u - src[9])
        mid = {k: cam_from_world.apply(j) for k, j in joints.items()}
        out, lab = [], []
        for k in sorted(mid):
            uv, ok = model.project(mid[k])
            inside = ok & model.in_image(uv)
            d = detect_hand(rng, uv, inside, inside.copy(), k.rsplit("_", 1)[1], model, det)
            if d is not None:
                out.append(parse_hand(d, "synth", i + 1, len(out)))
                lab.append(k)
        frames.append(FrameDetections(int(ep.frame_timestamps_ns[i]), out))
        hands.append(mid)
        labels.append(lab)
    return SynthEpisode(ep, frames, hands, labels)
