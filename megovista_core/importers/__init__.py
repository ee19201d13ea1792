"""Importers of foreign head-worn and VIO datasets into the recording contract (DESIGN 4.1).

One module per format — :mod:`.asl` (EuRoC MAV / ASL, TUM-VI), :mod:`.kitti` (KITTI
odometry), :mod:`.aria` (Project Aria VRS) — over shared pieces: :mod:`.source_cameras`
(pinhole-radtan, FISHEYE624 in numpy), :mod:`.resample` (exact KB4 targets, resampling maps,
KB4 refits), :mod:`.rig_conversion` (a foreign rig -> an all-KB4 calibration),
:mod:`.kalibr_source` (Kalibr camchains as calibration input), :mod:`.imu` and
:mod:`.output` (recording, reference folder, report). ``megovista import FORMAT SRC OUT``
is the command line.
"""
