"""The calibration wizard's steps, headless: plan poses → move and capture → detect → intrinsics →
hand-eye → validate → save. The UI's wizard drives the same steps (:class:`CalibrationFlow`).

The math lives in :mod:`fitngp.calibration` (it moves nothing); this module moves the arm, through
the scan's IK (pinocchio), ruckig segments and safety checks (:func:`fitngp.cell.scan.plan.plan_scan`
with the calibration poses as its viewpoints), so a calibration motion is checked exactly like a
scan. On the simulated cell the board is a textured patch on an empty table and the report adds
the errors against the simulated truth, including how much the calibrated hand-eye improves the
camera poses of a scan over the nominal one.

    fitngp calibrate --headless --sim [--out DIR]      (the command: fitngp.cli.calibrate)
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
from fitngp.calibration.handeye import HandEyeResult, calibrate_hand_eye, refine_hand_eye, with_hand_eye
from fitngp.calibration.intrinsics import IntrinsicsResult, calibrate_intrinsics, factory_intrinsics, intrinsics_error
from fitngp.calibration.planning import PlannedPose, plan_calibration_poses
from fitngp.calibration.validate import PoseErrorStats, camera_pose_errors, format_report
from fitngp.camera import Intrinsics
from fitngp.errors import InputError
from fitngp.geometry import pose_error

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
    if tcp_T_cam is None:
        from fitngp.cell.scan.plan import nominal_tcp_T_cam

        tcp_T_cam = nominal_tcp_T_cam(config)
    B = board_pose(config) if base_T_board is None else base_T_board
    limits = motion_limits(config.arm)
    ik = IKSolver(config.arm.model, limits.lower, limits.upper,
                  max_joint_step=config.scan.ik_max_joint_step_rad)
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
                  progress: Progress = _no_progress, should_stop: Callable[[], bool] = lambda: False,
                  on_capture: Callable[[Capture], None] | None = None) -> list[Capture]:
    """Run the planned moves (each ends with the settle time at rest) and capture at each pose.

    Returns early (with what it has) when ``should_stop()``; ``on_capture`` sees each capture as it
    is taken. Driver faults propagate typed."""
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
        truth = frame.info.get("base_T_cam_true") if isinstance(frame.info, dict) else None
        if truth is None and sim_world is not None:
            with sim_world.lock:
                truth = sim_world.true_base_T_cam()
        captures.append(Capture(move.view_index, np.asarray(frame.image), q, kin.fk(q), truth))
        if on_capture is not None:
            on_capture(captures[-1])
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
        # no seed from the camera: on the sim it reports the TRUE intrinsics, which would flatter the result
        intr = calibrate_intrinsics(detected, size, guess=None, distortion_model=cal.distortion_model)
    views = [with_pose(v, intr.intrinsics, cal.max_pnp_rms_px) for v in detected]
    by_index = {c.index: c for c in captures}
    usable = [v for v in views if v.ok and v.detection is not None]
    dets = [v.detection for v in usable if v.detection is not None]  # all of them (usable's filter)
    T = np.array([by_index[v.index].base_T_tcp for v in usable]).reshape(-1, 4, 4)
    C = np.array([v.cam_T_board for v in usable]).reshape(-1, 4, 4)
    he = calibrate_hand_eye(T, C, cal.method, max_disagreement_mm=cal.max_disagreement_mm,
                            max_disagreement_deg=cal.max_disagreement_deg, min_rotation_deg=cal.min_rotation_deg,
                            min_axis_spread_deg=cal.min_axis_spread_deg, view_indices=[v.index for v in usable])
    # the closed-form result refined on the corners' reprojection error (reported; saved if calibration.refine)
    k = intr.intrinsics
    X_ref, _, rms = refine_hand_eye(T, [d.corners for d in dets],
                                    [d.object_points for d in dets], k.K, np.asarray(k.dist),
                                    he.tcp_T_cam, he.base_T_board)
    he.methods["refined"] = X_ref
    he.agreement["refined"] = pose_error(X_ref, he.tcp_T_cam)
    he.refined_rms_px = rms
    if cal.refine:
        he = with_hand_eye(he, T, C, X_ref, f"{he.method}+refined")
        he.refined_rms_px = rms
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
# the whole flow, step by step


@dataclass
class CalibrationOutcome:
    """The result of a whole calibration: ``complete`` False when stopped before solving."""

    complete: bool
    plan: CalibrationPlan | None = None
    captures: list[Capture] = field(default_factory=list)
    solution: CalibrationSolution | None = None
    report: str = ""
    files: dict[str, Path] = field(default_factory=dict)
    scan_errors: dict[str, PoseErrorStats] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class StepResult:
    """What one wizard step shows (the fields the UI's wizard reads): ``ok`` (may it go on), a
    summary, an optional table (``columns``, ``rows``) and image, ``final`` False for interim updates."""

    ok: bool
    summary: str
    columns: tuple[str, ...] = ()
    rows: list[tuple[Any, ...]] = field(default_factory=list)
    image: str | Path | None = None
    final: bool = True


WIZARD_STEPS = ("board", "plan", "capture", "solve", "report", "save")


class CalibrationFlow:
    """The calibration's steps on a connected arm and camera, each callable (and repeatable) alone:
    :meth:`check_board`, :meth:`plan`, :meth:`capture`, :meth:`solve`, :meth:`validate`,
    :meth:`save`; :meth:`run_all` does them in order (headless) and :meth:`run_step` is what the
    UI's wizard calls. ``sim_world``: the simulated world (its truth joins the report; while the
    flow runs, the simulated table holds the board and no parts).

    The flow moves the arm and changes the simulated table, so only the cell may run it: the
    pipeline's calibrate stage (:meth:`run_all`) and :meth:`fitngp.cell.cell.Cell.run_wizard_step`
    (:meth:`run_step`), both from READY only."""

    def __init__(self, config, arm, camera, out: str | Path, *, sim_world=None, progress: Progress = _no_progress,
                 log: Callable[[str], None] = lambda s: None, should_stop: Callable[[], bool] | None = None):
        self.config = config
        self.arm = arm
        self.camera = camera
        self.out = Path(out)
        self.sim_world = sim_world
        self.progress = progress
        self.log = log
        self._stop_requested = False
        self._external_stop = should_stop or (lambda: False)
        from fitngp.cell.scan.plan import nominal_tcp_T_cam

        # what the cell believes now: a previous calibration (camera.hand_eye_file) or the nominal mount
        self.tcp_T_cam_nominal = nominal_tcp_T_cam(config)
        from fitngp.cell.hand_eye import hand_eye_in_use

        self.before_name = "nominal" if hand_eye_in_use(config).nominal else "previous"
        self.calibration_plan: CalibrationPlan | None = None
        self.captures: list[Capture] = []
        self.solution: CalibrationSolution | None = None
        self.report = ""
        self.scan_errors: dict[str, PoseErrorStats] = {}
        self.files: dict[str, Path] = {}
        self.timings: dict[str, float] = {}
        self._scene_before = None
        self._swapped = False
        self._wizard_images: list[Path] = []  # written by the wizard's steps; gone if it is abandoned
        # the board goes on the simulated table when a step runs, never here: building the flow
        # (the wizard opens) must not change the world a job may be scanning

    # --- the simulated table --------------------------------------------------------------

    def _put_board_on_table(self) -> None:
        w = self.sim_world
        patches = getattr(w.scene, "patches", None) or []
        if any(getattr(p, "name", "") == "charuco_board" for p in patches):
            return
        self._scene_before = w.scene
        self._swapped = True
        with w.lock:
            w.scene = calibration_scene(self.config, w.scene)
        self._reconnect_camera()

    def _reconnect_camera(self) -> None:
        # the simulated camera builds its renderer from the scene when it connects
        if getattr(self.camera, "is_connected", False):
            self.camera.close()
            self.camera.connect()

    def restore_scene(self) -> None:
        """Put the simulated scene back as it was before the calibration (parts on the table)."""
        if self.sim_world is not None and self._swapped:
            with self.sim_world.lock:
                self.sim_world.scene = self._scene_before
            self._scene_before = None
            self._swapped = False
            self._reconnect_camera()

    def should_stop(self) -> bool:
        return self._stop_requested or self._external_stop()

    # --- steps ----------------------------------------------------------------------------

    def intrinsics_guess(self) -> Intrinsics:
        return self.camera.intrinsics()

    def check_board(self) -> tuple[ViewResult, np.ndarray]:
        """Capture at the current pose and detect the board (the wizard's live board check)."""
        frame = self.camera.capture()
        image = np.asarray(frame.image)
        cal = self.config.calibration
        return analyse_view(0, image, self.config.board, self.intrinsics_guess(), cal.min_corners,
                            cal.max_pnp_rms_px), image

    def plan(self) -> CalibrationPlan:
        t = time.perf_counter()
        self.calibration_plan = plan_motion(self.config, np.asarray(self.arm.joint_positions(), float),
                                            self.intrinsics_guess(), self.tcp_T_cam_nominal)
        self.timings["plan_s"] = time.perf_counter() - t
        self.log(f"planned {len(self.calibration_plan.poses)} calibration poses; motion: "
                 f"{self.calibration_plan.motion.summary()}")
        return self.calibration_plan

    def capture(self, on_view: Callable[[Capture], None] | None = None) -> list[Capture]:
        """Visit the planned poses (re-planned from where the arm is now, so a repeat is safe)."""
        self.plan()
        t = time.perf_counter()
        assert self.calibration_plan is not None
        self.captures = capture_views(self.arm, self.camera, self.calibration_plan, model=self.config.arm.model,
                                      sim_world=self.sim_world, progress=self.progress,
                                      should_stop=self.should_stop, on_capture=on_view)
        self.timings["capture_s"] = time.perf_counter() - t
        return self.captures

    def solve(self) -> CalibrationSolution:
        if not self.captures:
            raise CalibrationError("nothing captured yet: run the capture step first")
        t = time.perf_counter()
        self.solution = solve_captures(self.config, self.captures, self.intrinsics_guess())
        self.timings["solve_s"] = time.perf_counter() - t
        return self.solution

    def validate(self) -> str:
        """The quality report (with the simulated truth when there is one)."""
        if self.solution is None:
            raise CalibrationError("nothing solved yet: run the solve step first")
        truth = None
        if self.sim_world is not None:
            t = time.perf_counter()
            self.scan_errors = scan_pose_errors(self.config, self.sim_world,
                                                {self.before_name: self.tcp_T_cam_nominal,
                                                 "calibrated": self.solution.hand_eye.tcp_T_cam})
            truth = truth_lines(self.config, self.sim_world, self.solution, self.captures, self.scan_errors)
            self.timings["validate_s"] = time.perf_counter() - t
        s = self.solution
        self.report = format_report(s.views, s.intrinsics, s.hand_eye, truth)
        return self.report

    def save(self) -> dict[str, Path]:
        if self.solution is None:
            raise CalibrationError("nothing solved yet: run the solve step first")
        if not self.report:
            self.validate()
        serial = self.config.camera.device_id or ("sim" if self.sim_world is not None else "")
        files = save_outputs(self.out, self.config, self.solution, self.report, self.captures, serial)
        files.update({f"board_{p.suffix[1:]}": p for p in write_printable(self.config.board, self.out / "board")})
        from fitngp.cell.hand_eye import record_current

        # the next job uses it: camera.hand_eye_file 'current' (the default) reads this record
        files["current"] = record_current(self.config, files["hand_eye"], files.get("intrinsics"))
        self.files = files
        self._wizard_images = []  # saved with the calibration: kept
        return files

    def run_all(self) -> CalibrationOutcome:
        """Every step in order (headless). Raises CalibrationError (bad data: exit 2 with what to
        change), UnsafePlan and driver faults (exit 1)."""
        t0 = time.perf_counter()
        try:
            if self.sim_world is not None:
                self._put_board_on_table()
            self.capture()
            if self.should_stop():
                return CalibrationOutcome(False, self.calibration_plan, self.captures, timings=self.timings)
            self.solve()
            self.validate()
            self.save()
        finally:
            self.restore_scene()
        self.timings["total_s"] = time.perf_counter() - t0
        return CalibrationOutcome(True, self.calibration_plan, self.captures, self.solution, self.report,
                                  self.files, self.scan_errors, self.timings)

    # --- the wizard's protocol ------------------------------------------------------------

    def run_step(self, step: str, update: Callable[[StepResult], None]) -> StepResult:
        """One wizard step (a name in :data:`WIZARD_STEPS`); raises on failure (the UI shows it)."""
        self._stop_requested = False
        if self.sim_world is not None:
            self._put_board_on_table()  # again after a save or an abandon: the step may be repeated
        if step == "board":
            v, image = self.check_board()
            path = self._annotated(image, v, self.out / "wizard" / "board_check.png")
            ok = v.ok
            text = (f"{v.n_corners} corners, PnP RMS {v.rms_px:.2f} px" if ok else f"not usable: {v.reason}")
            return StepResult(ok, text, ("corners", "markers", "rms px"),
                              [(v.n_corners, v.detection.n_markers if v.detection else 0, round(v.rms_px, 3))],
                              path)
        if step == "plan":
            p = self.plan()
            plan_rows = [(i, *(round(a, 1) for a in pp.angles_deg), round(pp.distance_m, 3))
                         for i, pp in enumerate(p.poses)]
            return StepResult(True, f"{len(p.poses)} poses; {p.motion.summary()}",
                              ("pose", "about x°", "about y°", "about z°", "distance m"), plan_rows)
        if step == "capture":
            rows: list[tuple[Any, ...]] = []

            def on_view(c: Capture) -> None:
                v = analyse_view(c.index, c.image, self.config.board, self.intrinsics_guess(),
                                 self.config.calibration.min_corners)
                rows.append((c.index, v.n_corners, round(v.rms_px, 3) if v.ok else "-", v.reason or "ok"))
                path = self.out / "wizard" / f"view_{c.index:03d}.png"
                update(StepResult(True, f"captured {len(rows)} views", ("pose", "corners", "rms px", "status"),
                                  list(rows), self._annotated(c.image, v, path), final=False))

            caps = self.capture(on_view)
            usable = sum(1 for r in rows if r[3] == "ok")
            return StepResult(usable >= 3 and not self.should_stop(),
                              f"{len(caps)} views captured, {usable} usable",
                              ("pose", "corners", "rms px", "status"), rows)
        if step == "solve":
            s = self.solve()
            he, k = s.hand_eye, s.intrinsics.intrinsics
            rows = [(m, round(mm, 3), round(deg, 4)) for m, (mm, deg) in he.agreement.items()]
            return StepResult(True, f"intrinsics fx {k.fx:.1f} px (RMS {s.intrinsics.rms_px:.3f} px); hand-eye "
                                    f"{he.method}: AX=XB {he.axxb_trans_mm:.2f} mm / {he.axxb_rot_deg:.3f}°",
                              (f"method vs {he.method}", "mm", "deg"), rows)
        if step == "report":
            return StepResult(True, self.validate())
        if step == "save":
            files = self.save()
            self.restore_scene()  # the integrator takes the board away: the parts are back for scans
            return StepResult(True, f"saved to {self.out}", ("file", "path"), [(k, str(v)) for k, v in files.items()])
        raise InputError(f"unknown calibration step {step!r}; steps: {', '.join(WIZARD_STEPS)}")

    def abandon(self) -> None:
        """Stop what runs (the arm stops at once); nothing is saved; the old files stay; the images
        the wizard's steps wrote are deleted."""
        self._stop_requested = True
        try:
            self.arm.stop()
        finally:
            self.restore_scene()
            self._remove_wizard_images()

    def _remove_wizard_images(self) -> None:
        """An abandoned wizard leaves nothing behind: the images its steps wrote are deleted."""
        for p in self._wizard_images:
            p.unlink(missing_ok=True)
        self._wizard_images = []
        folder = self.out / "wizard"
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()

    def _annotated(self, image: np.ndarray, v: ViewResult, path: Path) -> Path:
        import cv2

        from fitngp.io import write_image

        img = np.ascontiguousarray(image.copy())
        if v.detection is not None and v.detection.n_corners:
            for x, y in v.detection.corners:
                cv2.circle(img, (int(round(x)), int(round(y))), 4, (0, 255, 0), 1, cv2.LINE_AA)
        write_image(path, img)
        self._wizard_images.append(Path(path))
        return path


def calibrate_cell(config, arm, camera, out: str | Path, *, sim_world=None, progress: Progress = _no_progress,
                   log: Callable[[str], None] = lambda s: None,
                   should_stop: Callable[[], bool] = lambda: False) -> CalibrationOutcome:
    """Every step on a connected ``arm`` and ``camera``; saves to ``out`` (see :class:`CalibrationFlow`)."""
    return CalibrationFlow(config, arm, camera, out, sim_world=sim_world, progress=progress, log=log,
                           should_stop=should_stop).run_all()


def calibrate_configured(config, out: str | Path, *, progress: Progress = _no_progress,
                         log: Callable[[str], None] = lambda s: None) -> CalibrationOutcome:
    """:func:`calibrate_cell` on the drivers ``config`` names (built, connected, and closed
    again whatever happens); a simulated arm's world joins the report as the truth."""
    from fitngp.cell.drivers import build_drivers

    arm, camera, _gripper = build_drivers(config)
    arm.connect()
    try:
        camera.connect()
        try:
            return calibrate_cell(config, arm, camera, out, sim_world=getattr(arm, "world", None),
                                  progress=progress, log=log)
        finally:
            camera.close()
    finally:
        arm.close()


def wizard_flow(cell) -> CalibrationFlow:
    """The flow the UI's wizard drives, on the cell's devices; saves to ``calibration.out``."""
    config = cell.config
    return CalibrationFlow(config, cell.arm, cell.camera, config.output(config.calibration.out),
                           sim_world=getattr(cell, "sim_world", None), log=lambda s: None,
                           should_stop=getattr(cell, "_should_stop", None))


def run_calibration(ctx) -> CalibrationOutcome:
    """The cell's calibrate stage (:mod:`fitngp.cell.pipeline`): results go to ``<run>/calibration``."""

    def progress(k: int, n: int, message: str) -> None:
        ctx.progress(k, n, message)

    return calibrate_cell(ctx.config, ctx.arm, ctx.camera, ctx.run.root / "calibration", sim_world=ctx.sim_world,
                          progress=progress, log=ctx.log, should_stop=ctx.should_stop)
