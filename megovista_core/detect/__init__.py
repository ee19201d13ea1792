"""The ``detect`` stage (DESIGN 3): hands per MID frame, ownership, tracks.

The records and files (:mod:`.detections`: a hand detection, the external detections of
DESIGN 4.2, ``tracks.jsonl`` of DESIGN 4.4, one reader and one writer), the backends
(:mod:`.backends`: replay, :mod:`.mediapipe_backend` on virtual perspective views,
:mod:`.onnx_backend` for a user's detector), wearer/bystander ownership (:mod:`.ownership`),
tracking (:mod:`.tracker`, :mod:`.track_finalize`) and their front end (:mod:`.frontend`),
overlays to look at (:mod:`.overlay`) and ``megovista detect`` on a recording or a plain video
(:mod:`.run`, the stage's code path). The stage is :mod:`megovista_core.detect.stage` (not imported here: importing it registers
the stage).
"""
