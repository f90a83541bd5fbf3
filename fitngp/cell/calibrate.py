"""The calibration wizard's steps, headless: plan poses → move and capture → detect → intrinsics →
hand-eye → validate → save. The UI's wizard drives the same steps (:class:`CalibrationFlow`).

The math lives in :mod:`fitngp.calibration` (it moves nothing); this module moves the arm, through
the scan's IK (pinocchio), ruckig segments and safety checks (:func:`fitngp.cell.scan.plan.plan_scan`
with the calibration poses as its viewpoints), so a calibration motion is checked exactly like a
scan. On the simulated cell the board is a textured patch on an empty table and the report adds
the errors against the simulated truth, including how much the calibrated hand-eye improves the
camera poses of a scan over the nominal one.

    fitngp calibrate --headless --sim [--out DIR]
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fitngp.calibration.board import board_pose_on_table, board_size_m, board_texture, write_printable
from fitngp.calibration.detect import CalibrationError, ViewResult, analyse_view, with_pose
from fitngp.calibration.handeye import HandEyeResult, calibrate_hand_eye
from fitngp.calibration.intrinsics import IntrinsicsResult, calibrate_intrinsics, factory_intrinsics, intrinsics_error
from fitngp.calibration.planning import PlannedPose, plan_calibration_poses
from fitngp.calibration.validate import PoseErrorStats, camera_pose_errors, format_report
from fitngp.drivers.base import Intrinsics
from fitngp.errors import InputError, JobFailed
from fitngp.geometry import from_xyz_quat, pose_error

Progress = Callable[[int, int, str], None]


def _no_progress(k: int, n: int, message: str) -> None:
    pass


# ---------------------------------------------------------------------------------------------
# where the board is, and the simulated table that holds it


def board_pose(config) -> np.ndarray:
    """``base_T_board`` the cell expects (from ``calibration.board_centre`` / ``board_yaw_deg``);
    the board's surface is never below the table (a printed board lies on it)."""
    c = np.asarray(config.calibration.board_centre, float).copy()
    c[2] = max(c[2], float(config.cell.table_z))
    return board_pose_on_table(config.board, c, config.calibration.board_yaw_deg)


def calibration_scene(config, base_scene=None):
    """The simulated table for calibration: the configured scene's table, paper and lights, no
    parts (the integrator clears the table), and the board as a textured patch 1 mm above the table
    (the print on a plate, so the two planes never coincide)."""
    from fitngp.sim.scene import Scene, TexturedPatch, load_scene

    base = base_scene if base_scene is not None else load_scene(config.sim.scene)
    B = board_pose(config)
    B[2, 3] = max(B[2, 3], float(config.cell.table_z) + 0.001)
    empty = Scene("calibration", [], base.table_z, base.centre, list(base.lights), base.paper)
    return empty.with_patch(TexturedPatch(board_texture(config.board, 6000.0), board_size_m(config.board), B,
                                          name="charuco_board"))


# ---------------------------------------------------------------------------------------------
# planning through the scan's IK and safety checks


@dataclass
class CalibrationPlan:
    """Planned poses and the checked motion through them (a :class:`fitngp.cell.scan.plan.ScanPlan`)."""

    poses: list[PlannedPose]
    motion: Any
    skipped: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.motion.moves)


def plan_motion(config, start_q: np.ndarray, intr: Intrinsics, tcp_T_cam: np.ndarray | None = None,
                base_T_board: np.ndarray | None = None) -> CalibrationPlan:
    """Plan ``calibration.poses`` diverse poses that the arm reaches safely, and the motion through
    them from ``start_q``. Raises CalibrationError when too few poses are feasible and
    :class:`fitngp.cell.scan.safety.UnsafePlan` if a segment fails the safety checks. Moves nothing."""
    from fitngp.cell.scan.ik import IKSolver
    from fitngp.cell.scan.plan import plan_scan
    from fitngp.cell.scan.safety import UnsafePlan, Workspace, check_clearance
    from fitngp.cell.scan.trajectory import motion_limits
    from fitngp.cell.scan.viewpoints import Viewpoint

    cal = config.calibration
    tcp_T_cam = from_xyz_quat(config.camera.tcp_T_cam) if tcp_T_cam is None else tcp_T_cam
    B = board_pose(config) if base_T_board is None else base_T_board
    limits = motion_limits(config.arm)
    ik = IKSolver(config.arm.model, limits.lower, limits.upper,
                  max_joint_step=getattr(config.scan, "ik_max_joint_step_rad", 1.2))
    workspace = Workspace.from_cell(config.cell)
    home = np.asarray(config.arm.home, float)
    refused: list[str] = []
    # image "up" as at home, so the wrist turns little from home and between poses
    up_hint = tuple(-(ik.fk(home) @ tcp_T_cam)[:3, 1])

    def feasible(p: PlannedPose) -> bool:
        r = ik.solve(p.base_T_tcp, home)
        if not r.ok:
            refused.append(r.reason)
            return False
        try:
            check_clearance(r.q[None], tcp_T_cam, workspace, "pose", config.arm.model)
        except UnsafePlan as e:
            refused.append(str(e))
            return False
        return True

    poses = plan_calibration_poses(config.board, B, tcp_T_cam, intr, cal.poses, max_angle_deg=cal.max_angle_deg,
                                   distance_m=tuple(cal.distance_m), min_separation_mm=cal.min_separation_mm,
                                   min_separation_deg=cal.min_separation_deg, feasible=feasible, seed=cal.plan_seed,
                                   up_hint=up_hint)
    centre = B[:3, :3] @ np.array([*[s / 2 for s in board_size_m(config.board)], 0.0]) + B[:3, 3]
    views = []
    for i, p in enumerate(poses):
        d = p.base_T_cam[:3, 3] - centre
        el = float(np.degrees(np.arctan2(d[2], np.hypot(d[0], d[1]))))
        az = float(np.degrees(np.arctan2(d[1], d[0])))
        views.append(Viewpoint(i, 0, el, az, p.base_T_cam))
    scan = replace(config.scan, min_views=min(3, len(views)))
    motion = plan_scan(replace(config, scan=scan), start_q, views=views, tcp_T_cam=tcp_T_cam)
    skipped = [f"pose {s.index}: {s.reason}" for s in motion.skipped]
    return CalibrationPlan(poses, motion, skipped)


# ---------------------------------------------------------------------------------------------
# moving and capturing


@dataclass
class Capture:
    """One calibration capture: the image, the joints read at rest and the flange pose they give
    (nominal FK: what every scan uses), and in sim the TRUE camera pose."""

    index: int
    image: np.ndarray
    q: np.ndarray
    base_T_tcp: np.ndarray
    true_base_T_cam: np.ndarray | None = None


def capture_views(arm, camera, plan: CalibrationPlan, *, model: str = "ur5e", sim_world=None,
                  progress: Progress = _no_progress, should_stop: Callable[[], bool] = lambda: False) -> list[Capture]:
    """Run the planned moves (each ends with the settle time at rest) and capture at each pose.

    Returns early (with what it has) when ``should_stop()``. Driver faults propagate typed."""
    from fitngp.drivers.kinematics import Kinematics

    kin = Kinematics(model)
    captures: list[Capture] = []
    n = len(plan.motion.moves)
    for k, move in enumerate(plan.motion.moves):
        if should_stop():
            break
        progress(k, n, f"moving to pose {move.view_index}")
        arm.execute(move.trajectory)
        frame = camera.capture()
        q = np.asarray(arm.joint_positions(), float)
        truth = None
        if sim_world is not None:
            with sim_world.lock:
                truth = sim_world.true_base_T_cam()
        captures.append(Capture(move.view_index, np.asarray(frame.image), q, kin.fk(q), truth))
        progress(k + 1, n, f"captured pose {move.view_index}")
    return captures


# ---------------------------------------------------------------------------------------------
# solving


@dataclass
class CalibrationSolution:
    """Everything solved from the captures."""

    views: list[ViewResult]
    intrinsics: IntrinsicsResult
    hand_eye: HandEyeResult
    base_T_tcp: np.ndarray
    """(N, 4, 4) flange poses of the views used by the hand-eye, in ``hand_eye.view_indices`` order."""


def solve_captures(config, captures: list[Capture], camera_intrinsics: Intrinsics) -> CalibrationSolution:
    """Detect the board in every capture, get the intrinsics (calibrated or factory, per
    ``calibration.intrinsics``), solve each view's board pose, then the hand-eye. Raises
    CalibrationError with the reason when the data cannot give a trustworthy result."""
    cal = config.calibration
    detected = [analyse_view(c.index, c.image, config.board, None, cal.min_corners) for c in captures]
    if not any(v.ok for v in detected):
        reasons = sorted({v.reason for v in detected})
        raise CalibrationError(
            f"the board was not usable in any of {len(captures)} views ({'; '.join(reasons)}): check that the "
            "board lies at calibration.board_centre, that board.* matches the printed board, and the lighting")
    if cal.intrinsics == "factory":
        intr = factory_intrinsics(detected, camera_intrinsics)
    else:
        size = (camera_intrinsics.width, camera_intrinsics.height)
        intr = calibrate_intrinsics(detected, size, guess=camera_intrinsics, distortion_model=cal.distortion_model)
    views = [with_pose(v, intr.intrinsics, cal.max_pnp_rms_px) for v in detected]
    by_index = {c.index: c for c in captures}
    usable = [v for v in views if v.ok]
    T = np.array([by_index[v.index].base_T_tcp for v in usable]).reshape(-1, 4, 4)
    C = np.array([v.cam_T_board for v in usable]).reshape(-1, 4, 4)
    he = calibrate_hand_eye(T, C, cal.method, max_disagreement_mm=cal.max_disagreement_mm,
                            max_disagreement_deg=cal.max_disagreement_deg, min_rotation_deg=cal.min_rotation_deg,
                            min_axis_spread_deg=cal.min_axis_spread_deg, view_indices=[v.index for v in usable])
    return CalibrationSolution(views, intr, he, T)


# ---------------------------------------------------------------------------------------------
# validation against the simulated truth


def scan_pose_errors(config, sim_world, tcp_T_cam: dict[str, np.ndarray],
                     seed: int = 0) -> dict[str, PoseErrorStats]:
    """Camera pose errors of the configured scan (its planned views, from ``arm.home``) under each
    hand-eye in ``tcp_T_cam`` (name → 4×4): belief = nominal FK(joint reading) · hand-eye, truth =
    the simulated world's true FK · true hand-eye. Nothing moves: a pose error depends only on the
    joints, not on the images."""
    from fitngp.cell.scan.plan import plan_scan

    plan = plan_scan(config, np.asarray(config.arm.home, float))
    rng = np.random.default_rng(seed)
    qs = np.array([m.waypoint.q for m in plan.moves])
    readings = qs + rng.normal(0.0, config.sim.errors.joint_noise_std_rad, qs.shape)
    believed_tcp = np.array([sim_world.nominal_kin.fk(q) for q in readings])
    truth = np.array([sim_world.true_base_T_cam(q) for q in qs])
    return {name: camera_pose_errors(believed_tcp, X, truth) for name, X in tcp_T_cam.items()}


def truth_lines(config, sim_world, solution: CalibrationSolution, captures: list[Capture],
                scan_errors: dict[str, PoseErrorStats] | None) -> dict[str, str]:
    """The sim's truth section of the report."""
    X_true = sim_world.truth.tcp_T_cam_true
    X_nom = sim_world.truth.tcp_T_cam_nominal
    lines = {}
    for m, X in solution.hand_eye.methods.items():
        mm, deg = pose_error(X, X_true)
        lines[f"hand-eye {m:<10s} vs true"] = f"{mm:.3f} mm, {deg:.4f}°"
    mm, deg = pose_error(X_nom, X_true)
    lines["nominal hand-eye vs true"] = f"{mm:.3f} mm, {deg:.4f}°"
    e = intrinsics_error(solution.intrinsics.intrinsics, sim_world.intrinsics)
    lines["intrinsics vs true"] = (f"fx {e['fx_rel'] * 100:.3f} %, fy {e['fy_rel'] * 100:.3f} %, "
                                   f"cx {e['cx_px']:.2f} px, cy {e['cy_px']:.2f} px")
    used = {i for i in solution.hand_eye.view_indices}
    caps = [c for c in captures if c.index in used and c.true_base_T_cam is not None]
    if caps:
        T = np.array([c.base_T_tcp for c in caps])
        truth = np.array([c.true_base_T_cam for c in caps])
        lines["calibration views, nominal hand-eye"] = camera_pose_errors(T, X_nom, truth).line()
        lines["calibration views, calibrated"] = camera_pose_errors(T, solution.hand_eye.tcp_T_cam, truth).line()
    if scan_errors:
        for name, s in scan_errors.items():
            lines[f"scan camera poses, {name} hand-eye"] = s.line()
    lines["note"] = ("the arm reports nominal FK of its joint readings while the true arm has encoder offsets; "
                     "the hand-eye absorbs the part of that error that is constant in the flange frame, the rest "
                     "stays in every camera pose")
    return lines


# ---------------------------------------------------------------------------------------------
# saving


def save_outputs(out: Path, config, solution: CalibrationSolution, report: str, captures: list[Capture],
                 camera_serial: str = "") -> dict[str, Path]:
    from fitngp.calibration.store import save_hand_eye, save_intrinsics
    from fitngp.io import atomic_write_text, write_image

    out.mkdir(parents=True, exist_ok=True)
    he = solution.hand_eye
    intr = solution.intrinsics
    files = {"hand_eye": save_hand_eye(out / "hand_eye.yaml", he.tcp_T_cam, he.method, he.summary(),
                                       camera_serial=camera_serial,
                                       extra={"intrinsics_rms_px": intr.rms_px, "views": he.view_indices,
                                              "board": {"squares": [config.board.squares_x, config.board.squares_y],
                                                        "square_m": config.board.square_m,
                                                        "marker_m": config.board.marker_m,
                                                        "dictionary": config.board.dictionary}}),
             "intrinsics": save_intrinsics(out / "intrinsics.yaml", intr.intrinsics, intr.rms_px, camera_serial,
                                           len(intr.per_view_rms_px))}
    report_path = out / "report.txt"
    atomic_write_text(report_path, report + "\n")
    files["report"] = report_path
    views_dir = out / "views"
    for c in captures:
        write_image(views_dir / f"view_{c.index:03d}.png", c.image)
    files["views"] = views_dir
    return files


# ---------------------------------------------------------------------------------------------
# the whole flow


@dataclass
class CalibrationOutcome:
    """The result of :func:`calibrate_cell`: ``complete`` False when stopped before solving."""

    complete: bool
    plan: CalibrationPlan | None = None
    captures: list[Capture] = field(default_factory=list)
    solution: CalibrationSolution | None = None
    report: str = ""
    files: dict[str, Path] = field(default_factory=dict)
    scan_errors: dict[str, PoseErrorStats] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


def calibrate_cell(config, arm, camera, out: str | Path, *, sim_world=None, progress: Progress = _no_progress,
                   log: Callable[[str], None] = lambda s: None,
                   should_stop: Callable[[], bool] = lambda: False) -> CalibrationOutcome:
    """Every step on a connected ``arm`` and ``camera``; saves to ``out``. ``sim_world``: the
    simulated world (adds the truth to the report). Raises CalibrationError (bad data: exit 2
    with what to change), UnsafePlan / driver faults (exit 1)."""
    out = Path(out)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    cam_intr = camera.intrinsics()
    tcp_T_cam_nominal = from_xyz_quat(config.camera.tcp_T_cam)
    plan = plan_motion(config, np.asarray(arm.joint_positions(), float), cam_intr, tcp_T_cam_nominal)
    timings["plan_s"] = time.perf_counter() - t0
    log(f"planned {len(plan.poses)} calibration poses; motion: {plan.motion.summary()}")
    t = time.perf_counter()
    captures = capture_views(arm, camera, plan, model=config.arm.model, sim_world=sim_world, progress=progress,
                             should_stop=should_stop)
    timings["capture_s"] = time.perf_counter() - t
    if should_stop():
        return CalibrationOutcome(False, plan, captures, timings=timings)
    t = time.perf_counter()
    solution = solve_captures(config, captures, cam_intr)
    timings["solve_s"] = time.perf_counter() - t
    scan_errors: dict[str, PoseErrorStats] = {}
    truth = None
    if sim_world is not None:
        t = time.perf_counter()
        scan_errors = scan_pose_errors(config, sim_world, {"nominal": tcp_T_cam_nominal,
                                                            "calibrated": solution.hand_eye.tcp_T_cam})
        truth = truth_lines(config, sim_world, solution, captures, scan_errors)
        timings["validate_s"] = time.perf_counter() - t
    report = format_report(solution.views, solution.intrinsics, solution.hand_eye, truth)
    serial = getattr(config.camera, "device_id", "") or ("sim" if sim_world is not None else "")
    files = save_outputs(out, config, solution, report, captures, serial)
    files.update({f"board_{p.suffix[1:]}": p for p in write_printable(config.board, out / "board")})
    timings["total_s"] = time.perf_counter() - t0
    return CalibrationOutcome(True, plan, captures, solution, report, files, scan_errors, timings)


def run_calibration(ctx) -> CalibrationOutcome:
    """The cell's calibrate stage (:mod:`fitngp.cell.pipeline`): results go to ``<run>/calibration``."""

    def progress(k: int, n: int, message: str) -> None:
        ctx.progress(k, n, message)

    run_dir = getattr(ctx.run, "root", None) or getattr(ctx.run, "path", None) or Path(str(ctx.run))
    return calibrate_cell(ctx.config, ctx.arm, ctx.camera, Path(run_dir) / "calibration", sim_world=ctx.sim_world,
                          progress=progress, log=ctx.log, should_stop=ctx.should_stop)


# ---------------------------------------------------------------------------------------------
# the command line


def _sim_cell(config):
    """(world, arm, camera) of the simulated cell with the board on an empty table."""
    from fitngp.sim.world import SimWorld

    world = SimWorld(config.sim, config.arm, config.camera)
    world.scene = calibration_scene(config)
    try:
        from fitngp.sim.arm import SimArm
        from fitngp.sim.camera import SimCamera
    except ImportError as e:
        raise JobFailed(f"the simulated arm or camera is not built yet ({e.name})") from None
    return world, SimArm(world), SimCamera(world)


def cmd_calibrate(args) -> int:
    """``fitngp calibrate [--headless] [--sim] [--out DIR]``."""
    from fitngp.config import load_config, with_overrides

    config = load_config(args.config)
    if args.sim:
        config = with_overrides(config, arm={"driver": "sim"}, camera={"driver": "sim"})
    if not args.headless:
        try:
            from fitngp.tui.app import run_app
        except ImportError:
            raise InputError("the calibration wizard UI is not available; use --headless") from None
        return int(run_app(config, screen="calibrate") or 0)
    out = Path(args.out) if args.out else config.resolve(config.calibration.out)
    if config.arm.driver == "sim" and config.camera.driver == "sim":
        world, arm, camera = _sim_cell(config)
    else:
        from fitngp.cell.drivers import build_drivers

        world = None
        drivers = build_drivers(config)
        arm, camera = drivers.arm, drivers.camera

    def progress(k: int, n: int, message: str) -> None:
        print(f"[{k:2d}/{n}] {message}", flush=True)

    arm.connect()
    try:
        camera.connect()
        try:
            outcome = calibrate_cell(config, arm, camera, out, sim_world=world, progress=progress,
                                     log=lambda s: print(s, flush=True))
        finally:
            camera.close()
    finally:
        arm.close()
    print(outcome.report)
    print("")
    for name, path in outcome.files.items():
        print(f"wrote {name}: {path}")
    print("timings: " + ", ".join(f"{k} {v:.1f}" for k, v in outcome.timings.items()))
    return 0
