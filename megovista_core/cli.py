"""The ``megovista`` command line (DESIGN 9). Exit codes: 0 success, 2 bad input, 1 otherwise.

The library's own commands are here; the service's (``serve``, ``db``, ``apikey``), the fleet's
(``worker``, ``beat``) and the benchmark (``bench``) join through the ``megovista.commands``
entry-point group, so the library imports none of them (an install without the ``service``
extra simply has no service commands).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from importlib.metadata import entry_points
from pathlib import Path
from typing import Sequence

from megovista_core.errors import InputError, MegovistaError
from megovista_core.progress import progress_printer

COMMAND_ENTRY_POINTS = "megovista.commands"


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH, e.g. 800x800, got {text!r}") from None


def cmd_simulate(a: argparse.Namespace) -> int:
    from megovista_core.sim.episode import SimConfig, simulate_episode
    from megovista_core.sim.planted import PlantedFailure

    cfg = SimConfig(seed=a.seed, day=a.day, seconds=a.seconds, fps=a.fps, width=a.size[0],
                    height=a.size[1], bystanders=a.bystanders,
                    calibration_capture=a.calibration_capture, mocap_noise=a.mocap_noise, touch=a.touch,
                    with_imu=not a.no_imu, workers=a.workers,
                    plants=tuple(PlantedFailure.parse(p) for p in a.plant or ()))
    report = simulate_episode(cfg, Path(a.out), progress=progress_printer("simulate"))
    print(json.dumps(report, indent=2))
    return 0


def cmd_validate(a: argparse.Namespace) -> int:
    from megovista_core.recording.validate import validate_recording

    summary = validate_recording(Path(a.recording))
    print(summary.text())
    return 0


def params_arg(text: str) -> dict:
    """``--params``: a JSON object, inline or ``@FILE``."""
    try:
        raw = Path(text[1:]).read_text() if text.startswith("@") else text
        value = json.loads(raw)
    except (OSError, ValueError) as e:
        raise argparse.ArgumentTypeError(f"--params must be a JSON object or @FILE: {e}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError("--params must be a JSON object {stage: {field: value}}")
    return value


def input_arg(text: str) -> tuple[str, str]:
    """``--input``: ``NAME=PATH``."""
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"--input is NAME=PATH, got {text!r}")
    return name, path


def cmd_process(a: argparse.Namespace) -> int:
    from megovista_core.pipeline import local_plan, publish_labels, run_local

    out = Path(a.out)
    plan = local_plan(a.stages)
    inputs = {"detections": a.detections, "mano_dir": a.mano_dir, "stereo_onnx": a.stereo_onnx,
              "hand_detector_onnx": a.hand_detector_onnx, **dict(a.input or [])}
    t0 = time.perf_counter()
    runs = run_local(Path(a.recording), out / "work", plan, a.params, inputs,
                     progress_factory=progress_printer, cpus=a.cpus)
    wall = time.perf_counter() - t0
    manifest = publish_labels(plan, runs, out)
    for name, r in runs.items():
        m = r.manifest
        state = ("reused" if r.skipped else f"{m['wall_time_s']:.1f} s wall, {m.get('cpu_time_s', 0):.1f} s CPU "
                 f"on {m.get('cpus') or '?'} CPU(s), {m.get('decode', {}).get('cpu_s', 0):.1f} s decoding")
        print(f"{name:>8}: {state}  ({r.folder})")
    print(f"labels in {out} ({manifest.name} written); {wall:.1f} s end to end")
    return 0


def cmd_handeye(a: argparse.Namespace) -> int:
    from megovista_core.eval.handeye import handeye_from_folders

    result = handeye_from_folders(Path(a.labels), Path(a.reference))
    Path(a.output).write_text(json.dumps(result.cluster_from_rig.to_dict(), indent=2) + "\n")
    print(result.text())
    return 0


def cmd_eval(a: argparse.Namespace) -> int:
    from megovista_core.eval.protocol import evaluate_episode, format_report

    report = evaluate_episode(Path(a.labels), Path(a.reference), Path(a.cluster_from_rig),
                              Path(a.recording))
    print(json.dumps(report, indent=2) if a.json else format_report(report))
    return 0


def cmd_import(a: argparse.Namespace) -> int:
    """``megovista import FORMAT SRC OUT``: a foreign dataset into a recording (+ reference)."""
    from megovista_core.importers.cli_options import run_import

    report = run_import(a.format, Path(a.src), Path(a.out), a)
    print(json.dumps(report.to_dict(), indent=2) if a.json else report.text())
    return 0


def cmd_export(a: argparse.Namespace) -> int:
    """``megovista export FORMAT LABELS OUT``: a label folder into LeRobot, EgoDex HDF5,
    Foxglove MCAP or Rerun."""
    from megovista_core.labels.exports import export_labels

    options = {}
    if a.task:
        options["task"] = a.task
    if a.image_every != 1:
        options["image_every"] = a.image_every
    summary = export_labels(a.format, Path(a.labels), Path(a.out), recording=a.recording, **options)
    if a.json:
        print(json.dumps(summary, indent=2))
    else:
        extra = f", {summary['images']} MID images" if summary.get("images") else ""
        print(f"{a.format}: {summary['frames']} frames{extra} -> {a.out}")
    return 0


def cmd_demo(a: argparse.Namespace) -> int:
    from megovista_core.demo import run_demo

    return run_demo(Path(a.out), seconds=a.seconds, size=a.size)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="megovista", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="write a synthetic episode with a mocap-like reference")
    s.add_argument("out")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--day", type=int, default=0, help="capture day: fixes cluster_from_rig and the rig's calibration")
    s.add_argument("--seconds", type=float, default=10.0)
    s.add_argument("--fps", type=float, default=60.0)
    s.add_argument("--size", type=_size, default=(800, 800), help="WxH of each camera")
    s.add_argument("--bystanders", type=int, default=0)
    s.add_argument("--calibration-capture", action="store_true",
                   help="a hand-eye calibration capture (large rotations about all axes)")
    s.add_argument("--mocap-noise", action="store_true", help="add marker-mocap noise to the reference")
    s.add_argument("--touch", action="store_true", help="a bystander's hand touches the wearer's (1.5 s)")
    s.add_argument("--no-imu", action="store_true", help="a rig without an IMU (no /imu topic)")
    s.add_argument("--workers", type=int, default=0, help="rendering processes (0: all cores)")
    s.add_argument("--plant", action="append", metavar="KIND:HAND:START_S:DURATION_S[:DU,DV]",
                   help="plant a detector failure of a wearer hand in detections.jsonl (repeatable): "
                        "bystander, swap, frozen, offset (DU,DV pixels) or missed; recorded in "
                        "reference/planted_failures.json")
    s.set_defaults(func=cmd_simulate)

    v = sub.add_parser("validate", help="check a recording against the contract")
    v.add_argument("recording")
    v.set_defaults(func=cmd_validate)

    pr = sub.add_parser("process", help="run the pipeline in-process (embedded mode)")
    pr.add_argument("recording")
    pr.add_argument("out")
    pr.add_argument("--detections", help="external detections (DESIGN 4.2, JSON Lines)")
    pr.add_argument("--mano-dir", help="folder with the official MANO_RIGHT.pkl / MANO_LEFT.pkl")
    pr.add_argument("--stereo-onnx", help="a FoundationStereo ONNX export")
    pr.add_argument("--hand-detector-onnx", help="an ego-aware hand detector (ONNX; with the onnx backend)")
    pr.add_argument("--input", action="append", type=input_arg, metavar="NAME=PATH",
                    help="another user input a (plug-in) stage declares")
    pr.add_argument("--params", type=params_arg, default=None,
                    help='stage parameters, nested JSON (or @FILE): \'{"qc": {"gates": {"max_scale_error": 0.03}}}\'; '
                         '{"detect": {"preset": "mediapipe"}} picks a preset')
    pr.add_argument("--stages", nargs="+", help="stages to run (dependencies are added)")
    pr.add_argument("--cpus", type=int, default=None,
                    help="CPU budget (default: the machine's cores): stages whose inputs are ready run "
                         "side by side, threads capped at each one's share; 1 runs them one after another")
    pr.set_defaults(func=cmd_process)

    h = sub.add_parser("handeye", help="solve cluster_from_rig from a calibration capture")
    h.add_argument("labels")
    h.add_argument("reference")
    h.add_argument("-o", "--output", required=True)
    h.set_defaults(func=cmd_handeye)

    e = sub.add_parser("eval", help="score labels against a reference (DESIGN 5)")
    e.add_argument("labels")
    e.add_argument("reference")
    e.add_argument("--cluster-from-rig", required=True)
    e.add_argument("--recording", required=True)
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_eval)

    im = sub.add_parser("import", help="import EuRoC/ASL, TUM-VI, KITTI or Aria data as a recording")
    im.add_argument("format", choices=["euroc", "asl", "tumvi", "kitti", "aria"])
    im.add_argument("src", help="dataset folder (ASL, KITTI sequence) or Aria .vrs file")
    im.add_argument("out", help="the recording (.mcap) to write")
    im.add_argument("--reference", help="also write a reference folder (DESIGN 4.3) here")
    im.add_argument("--calibration", help="Kalibr camchain(-imucam).yaml (euroc/tumvi)")
    im.add_argument("--imu-calibration", help="Kalibr imu.yaml (euroc/tumvi)")
    im.add_argument("--ground-truth", help="ground-truth pose CSV (euroc/tumvi; default: searched)")
    im.add_argument("--fps", type=float, default=10.0, help="KITTI frame rate without times.txt")
    im.add_argument("--cameras", help="euroc/tumvi: names of cam0,cam1,... (default mid,left); "
                    "aria: mid=LABEL,left=LABEL,right=LABEL")
    im.add_argument("--imu", help="Aria IMU label (default: the highest-rate IMU)")
    im.add_argument("--detections", help="Aria: where to write the on-device hand tracking")
    im.add_argument("--no-detections", action="store_true", help="Aria: skip the hand tracking")
    im.add_argument("--image-format", choices=["png", "jpeg"], default="png")
    im.add_argument("--max-frames", type=int, help="write at most this many rig frames")
    im.add_argument("--size", type=_size, help="WxH of every imported camera (default: the source's)")
    im.add_argument("--json", action="store_true", help="print the report as JSON")
    im.set_defaults(func=cmd_import)

    from megovista_core.labels.exports import FORMATS as EXPORT_FORMATS

    x = sub.add_parser("export", help="export a label folder: lerobot | egodex-hdf5 | foxglove-mcap | rerun")
    x.add_argument("format", choices=list(EXPORT_FORMATS))
    x.add_argument("labels", help="a label folder (DESIGN 4.4)")
    x.add_argument("out", help="lerobot: a folder; egodex-hdf5 / foxglove-mcap / rerun: the file")
    x.add_argument("--recording", help="the episode's recording: MID intrinsics (egodex-hdf5) and "
                                       "images (foxglove-mcap, rerun)")
    x.add_argument("--image-every", type=int, default=1, help="every N-th MID image (with --recording)")
    x.add_argument("--task", help="lerobot: the episode's task text")
    x.add_argument("--json", action="store_true", help="print the summary as JSON")
    x.set_defaults(func=cmd_export)

    d = sub.add_parser("demo", help="the main job on the embedded default (no servers)")
    d.add_argument("out", nargs="?", default="demo")
    d.add_argument("--seconds", type=float, default=4.0)
    d.add_argument("--size", type=_size, default=(400, 400))
    d.set_defaults(func=cmd_demo)
    from megovista_core.detect.run import add_detect_command
    add_detect_command(sub)
    for ep in entry_points(group=COMMAND_ENTRY_POINTS):
        try:
            ep.load()(sub)
        except ImportError:  # an extra that is not installed (e.g. megovista[service])
            continue
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        print(f"error: {_where(e)}{e}", file=sys.stderr)
        return 2
    except MegovistaError as e:
        print(f"error: {_where(e)}{e}", file=sys.stderr)
        return 1


def _where(e: Exception) -> str:
    stage = getattr(e, "stage", None)
    return f"[stage {stage}] " if stage else ""


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
