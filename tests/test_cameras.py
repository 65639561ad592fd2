"""A camera beside (or instead of) the tracker, against ground truth: simulated arms whose
camera (on the flange) or board (on the flange, the camera fixed) is seen in images; pixels
projected with radial-tangential distortion. Noise-free recovery by every method that takes
them, on two robots (one whose nominal is 264 mm off); the hand-eye start from a tool tens of
degrees off; the projection's and the residuals' derivatives against finite differences; the
covariance and the fit test against a Monte Carlo spread; files as OpenCV and ROS write
them; bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations
from casadical.calibration import calibrate
from casadical.coordinates.jacobian import apply_step, free_basis, weighted_jacobian
from casadical.data.camera import Camera, board_in_camera, camera_residuals, chessboard, hand_eye, projected
from casadical.data.frames import rigid_fit
from casadical.data.instruments import Instrument
from casadical.data.measurements import simulate_images
from casadical.errors import CalibrationError
from casadical.io.instruments import load_instruments
from casadical.io.measurements import ReadOptions, load_measurements, save_measurements
from casadical.kinematics.lie import invert_transform, transform_from_twist
from casadical.problem import Problem, weighted_residuals
from tests.conftest import load_problem, one_line_error, run_cli
from tests.test_instruments import _predicted_variance

PAIRS = {
    "ur5": ("ur5_nominal", "ur5_actual"),
    "robot6": ("robot6_nominal", "robot6_strict"),
    "panda": ("panda_nominal", "panda_actual"),
}
DISTORTION = (-0.1, 0.02, 1e-3, -5e-4, 0.0)


def camera(mount: str, noise: float = 0.5) -> Instrument:
    """A 1280 x 960 camera (f = 900 px) with distortion, seeing a 9 x 6 chessboard of 30 mm."""
    cam = Camera(mount, (900.0, 905.0, 640.0, 480.0), DISTORTION, (1280, 960), chessboard(9, 6, 30.0))
    return Instrument("cam", "camera", noise, camera=cam)


def images(actual, inst: Instrument, configurations: int = 60, rng=None, seed: int = 2):
    """The first ``configurations`` images of the board at configurations within 400 mm of a
    first one that see it within the camera's view angle, the board (or the camera) 600 mm
    along its tool axis there."""
    motor = sample_configurations(actual, 4000, np.random.default_rng(seed))
    F = actual.forward_kinematics(motor)
    view = transform_from_twist(np.r_[-120.0, -75.0, 600.0, 0, 0, 0])
    fixed = F[0] @ (view if inst.camera.mount == "hand" else invert_transform(view))
    near = motor[np.linalg.norm(F[:, :3, 3] - F[0, :3, 3], axis=1) < 400]
    data = simulate_images(actual, near, inst, fixed, rng)
    return data.subset(np.flatnonzero(data.pose_groups() < configurations)), fixed


def aligned_error(actual, model, n: int = 300) -> float:
    """The largest error of the tool frame (its origin and points 100 mm along x and y) over
    the ranges after the best rigid motion: the robot's place is a gauge the images do not fix."""
    q = sample_configurations(actual, n, np.random.default_rng(5))
    tips = np.array([[0, 0, 0, 1], [100, 0, 0, 1], [0, 100, 0, 1]], float).T
    pa = (actual.forward_kinematics(q) @ tips).transpose(0, 2, 1)[..., :3].reshape(-1, 3)
    pm = (model.forward_kinematics(q) @ tips).transpose(0, 2, 1)[..., :3].reshape(-1, 3)
    T = rigid_fit(pm, pa)
    return float(np.linalg.norm(pm @ T[:3, :3].T + T[:3, 3] - pa, axis=1).max())


@pytest.mark.parametrize(
    ("robot", "mount", "method"),
    [
        ("ur5", "hand", "free"),
        ("ur5", "hand", "constrained"),
        ("ur5", "hand", "projection"),
        ("ur5", "fixed", "free"),
        ("ur5", "fixed", "constrained"),
        ("ur5", "hand", "explicit"),
        ("ur5", "fixed", "explicit"),
        ("robot6", "hand", "free"),
        ("robot6", "hand", "constrained"),
        ("panda", "hand", "explicit"),
    ],
)
def test_noise_free_images_recover_the_robot(robot, mount, method):
    """Noise-free images of a board: every method recovers the arm and its tool (the camera,
    or the board on the flange) to 1e-6 mm over the ranges, up to the rigid motion the unknown
    board's (or camera's) pose takes (held at the first axes); the tool's orientation is
    calibrated (the hand-eye rotation), not held. The Panda, whose intersecting(1, 2) the
    constrained method's rules cannot keep, by the explicit method with every relation kept."""
    nom, act = (load_problem(x) for x in PAIRS[robot])
    data, _ = images(act, camera(mount))
    res = calibrate(nom, data, method)
    assert res.verdict in ("ok", "imprecise"), res.message
    assert aligned_error(act, res.robot) < 1e-6
    assert aligned_error(act, nom) > 40
    assert not {"tool.wx", "tool.wy", "tool.wz"} & set(res.unobserved)
    assert {"J1.rot_n1", "J1.rot_n2", "J1.trans_n1", "J1.trans_n2"} <= set(res.unobserved)
    assert res.residual_unit == "px"
    said = "; ".join(res.notes)
    on = "camera on the flange" if mount == "hand" else "camera, fixed"
    assert f"contacts: cam ({on}, {data.n_poses} rows, noise 0.5 px" in said


@pytest.mark.parametrize(("mount", "degrees"), [("hand", 60), ("hand", 150), ("fixed", 60), ("fixed", 150)])
def test_a_tool_tens_of_degrees_off_is_calibrated(mount, degrees):
    """A camera (or board) stated tens of degrees and 150 mm from where it is, eleven images
    of the UR5 (42 mm off): the arm recovered to 1e-6 mm from the hand-eye start (Park and
    Martin), which says so. From the model's tool at 60 degrees the fit did not converge
    (100 iterations, 6 m off); the closed form from consecutive images alone, 142 mm and 7.6
    degrees from the truth with a camera on the flange, ended not-converged 244 mm off from 60
    and 150 degrees: every pair of images gives the start that fits (measured, not asserted)."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    data, _ = images(act, camera(mount), configurations=11)
    off = transform_from_twist(np.r_[90.0, -120.0, 0.0, np.radians(degrees) * np.array([1, 2, -1]) / np.sqrt(6)])
    res = calibrate(nom.replace(tool=nom.tool @ off), data, "free")
    assert res.verdict in ("ok", "imprecise"), res.message
    assert aligned_error(act, res.robot) < 1e-6
    assert any("started from the hand-eye equation" in n for n in res.notes)


def test_simulated_and_designed_images_keep_the_board_within_the_view_angle(tmp_path):
    """A board seen more obliquely than the camera's ``max_view_deg`` is no image (a detector
    loses its corners): the simulated images and the design's candidates keep it within the
    angle, fewer of them at a tighter one; the instruments file states the angle, and a bad
    one is refused naming the file and the key."""
    from casadical.data.camera import camera_and_board, view_angle_deg
    from casadical.design import image_design_space

    act = load_problem(PAIRS["ur5"][1])
    motor = sample_configurations(act, 4000, np.random.default_rng(2))
    F = act.forward_kinematics(motor)
    fixed = invert_transform(F[0] @ transform_from_twist(np.r_[-120.0, -75.0, 600.0, 0, 0, 0]))
    near = motor[np.linalg.norm(F[:, :3, 3] - F[0, :3, 3], axis=1) < 400]
    counts = {}
    for limit in (90.0, 60.0, 40.0):
        inst = camera("fixed")
        inst = dataclasses.replace(inst, camera=dataclasses.replace(inst.camera, max_view_deg=limit))
        data = simulate_images(act, near, inst, fixed)
        first = np.unique(data.pose_groups(), return_index=True)[1]
        C, B = camera_and_board(inst.camera, act.forward_kinematics(data.motor[first]), fixed)
        assert view_angle_deg(inst.camera, C, B).max() <= limit
        counts[limit] = first.size
        if limit == 40.0:
            space = image_design_space(act, near, inst, fixed, min_points=6)
            C, B = camera_and_board(inst.camera, act.forward_kinematics(space.motor), fixed)
            assert space.motor.shape[0] == first.size and view_angle_deg(inst.camera, C, B).max() <= limit
    # measured: 225, 101 and 42 images of the 301 configurations near the first
    assert counts[90.0] > counts[60.0] > counts[40.0] > 0, counts
    toml = tmp_path / "cam.toml"
    entry = (
        '[[instrument]]\nname = "cam"\nkind = "camera"\nmount = "fixed"\nmatrix = [900, 905, 640, 480]\n'
        "image_size = [1280, 960]\nboard = { columns = 9, rows = 6, square_mm = 30.0 }\n"
    )
    toml.write_text(entry)
    assert load_instruments(toml)[0].camera.max_view_deg == 60.0
    toml.write_text(entry + "max_view_angle_deg = 45\n")
    assert load_instruments(toml)[0].camera.max_view_deg == 45.0
    for bad in ("0", "120", '"steep"'):
        toml.write_text(entry + f"max_view_angle_deg = {bad}\n")
        with pytest.raises(CalibrationError, match=r"cam\.toml.*max_view_angle_deg"):
            load_instruments(toml)


def test_hand_eye_solves_ax_xb_and_refuses_one_axis():
    """Park and Martin's closed form against a known X from exact motions; motions about one
    axis only leave X's rotation about it open: refused in words."""
    rng = np.random.default_rng(4)
    X = transform_from_twist(np.r_[20.0, -35.0, 80.0, 0.3, -0.2, 0.9])
    A = np.array([transform_from_twist(rng.normal(0, [200, 200, 200, 0.8, 0.8, 0.8])) for _ in range(6)])
    B = np.array([invert_transform(X) @ a @ X for a in A])
    assert np.abs(hand_eye(A, B) - X).max() < 1e-9
    turn = np.array([transform_from_twist(np.r_[0, 0, 0, 0, 0, t]) for t in (0.3, 0.7, -0.4)])
    with pytest.raises(CalibrationError, match="parallel axes"):
        hand_eye(turn, np.array([invert_transform(X) @ a @ X for a in turn]))


def test_the_projection_and_its_derivatives_against_finite_differences():
    """The pixels' derivative by the point, by the moving frame's twist and by the fixed
    pose's, for both mounts, with distortion, against central differences (1e-6 relative);
    one image's board pose from its pixels exactly (planar and not)."""
    rng = np.random.default_rng(0)
    for mount in ("hand", "fixed"):
        cam = camera(mount).camera
        x = np.column_stack([rng.uniform(-200, 200, (20, 2)), rng.uniform(400, 900, 20)])
        uv, D = projected(cam, x)
        for k in range(3):
            e = np.zeros(3)
            e[k] = 1e-4
            fd = (projected(cam, x + e)[0] - projected(cam, x - e)[0]) / 2e-4
            assert np.abs(fd - D[:, :, k]).max() < 1e-6 * np.abs(D).max()
        frames = np.repeat([transform_from_twist(rng.normal(0, [50, 50, 50, 0.3, 0.3, 0.3]))], 54, 0)
        fixed = transform_from_twist(rng.normal(0, [300, 300, 300, 1, 1, 1]))
        pts, obs = np.arange(54), rng.normal(0, 1, (54, 2))
        _, dframe, dfixed = camera_residuals(cam, fixed, frames, pts, obs)
        for k in range(6):
            e = np.zeros(6)
            e[k] = 1e-6
            up, down = transform_from_twist(e), transform_from_twist(-e)
            fd = (
                camera_residuals(cam, fixed, up @ frames, pts, obs)[0]
                - camera_residuals(cam, fixed, down @ frames, pts, obs)[0]
            )
            assert np.abs(fd / 2e-6 - dframe[:, :, k]).max() < 1e-6 * np.abs(dframe).max()
            fd = (
                camera_residuals(cam, up @ fixed, frames, pts, obs)[0]
                - camera_residuals(cam, down @ fixed, frames, pts, obs)[0]
            )
            assert np.abs(fd / 2e-6 - dfixed[:, :, k]).max() < 1e-6 * np.abs(dfixed).max()
    Tcb = transform_from_twist(np.r_[-100.0, -60.0, 600.0, 0.2, -0.1, 0.05])
    for board in (chessboard(9, 6, 25.0), rng.uniform(-100, 100, (30, 3))):
        cam = Camera("hand", (900.0, 905.0, 640.0, 480.0), DISTORTION, (1280, 960), board)
        uv = projected(cam, board @ Tcb[:3, :3].T + Tcb[:3, 3])[0]
        assert np.abs(board_in_camera(cam, np.arange(len(board)), uv) - Tcb).max() < 1e-6


def test_the_jacobian_is_the_eliminated_residuals_derivative():
    """At an exact fit the weighted Jacobian of camera rows (the board's pose eliminated) is
    the finite-difference derivative of the residuals with the pose refitted at every model."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    data, _ = images(act, camera("hand"), configurations=30)
    problem = Problem(nominal=act, data=data, noise=NoiseModel())
    basis = free_basis(act, problem)
    _, J = weighted_jacobian(act, problem, basis)
    rng = np.random.default_rng(1)
    for _ in range(4):
        d = rng.normal(0, 1, basis.k)
        d *= 1e-6 / np.linalg.norm(d)
        up = weighted_residuals(apply_step(act, basis, d), data, problem.noise)[0].reshape(-1)
        down = weighted_residuals(apply_step(act, basis, -d), data, problem.noise)[0].reshape(-1)
        assert np.abs((up - down) / 2 - J @ d).max() < 1e-5 * np.abs(J @ d).max()


def test_the_covariance_and_the_fit_test_match_a_monte_carlo_spread():
    """40 noisy sets of images (0.5 px) of the same configurations, the board on the flange:
    the spread of the calibrated tool origin at test configurations against the covariance's
    prediction (within 30 %: the spread of 40 draws; measured 1.25 at 40, 1.14 at 120 draws),
    and the mean chi-square per degree of freedom against 1 (within 2 %: the fixed camera's 6
    unknowns taken off the degrees of freedom; measured 0.9998 at 120 draws)."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    inst = camera("fixed")
    clean, fixed = images(act, inst, configurations=30)
    test_q = sample_configurations(act, 8, np.random.default_rng(21))
    points, predicted, ratios = [], None, []
    for k in range(40):
        rng = np.random.default_rng(100 + k)
        shift = np.zeros_like(clean.position)
        shift[:, :2] = rng.normal(0, 0.5, (clean.n_poses, 2))
        noisy = dataclasses.replace(clean, position=clean.position + shift)
        res = calibrate(nom, noisy, "free")
        assert res.verdict in ("ok", "imprecise"), res.message
        ratios.append(res.fit.chi2 / res.fit.dof)
        points.append(res.robot.forward_kinematics(test_q)[:, :3, 3])
        if predicted is None:
            predicted = _predicted_variance(res, test_q)
    spread = np.var(np.array(points), axis=0, ddof=1).sum(axis=1)
    assert np.mean(spread) == pytest.approx(np.mean(predicted), rel=0.3)
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.02)


def _beside_tracker(act):
    """Images of 40 configurations, then a tracker's positions of the camera's origin at 30
    others."""
    data, _ = images(act, camera("hand"), configurations=40)
    from casadical import simulate

    q = sample_configurations(act, 30, np.random.default_rng(8))
    tracker = simulate(act, q)
    tracker = dataclasses.replace(tracker, has_orientation=np.zeros(30, bool))
    both = dataclasses.replace(
        data,
        **{
            name: np.concatenate([getattr(data, name), getattr(tracker, name)])
            for name in ("motor", "position", "rotation", "has_orientation", "target")
        },
        instrument=np.concatenate([data.instrument, np.full(30, -1)]),
    )
    return both


def test_a_camera_beside_tracker_positions():
    """A tracker's positions of the camera's origin beside the images: both fitted, the arm
    recovered exactly, the residuals' unit said for both."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    both = _beside_tracker(act)
    res = calibrate(nom, both, "free", register=False)
    assert res.verdict in ("ok", "imprecise"), res.message
    assert aligned_error(act, res.robot) < 1e-6
    assert res.residual_unit == "mm (px on the camera's rows)"


def test_a_position_unit_converts_the_trackers_rows_not_the_pixels(tmp_path):
    """The images beside the tracker's positions written in metres and read so: every row
    as it was (the pixels and board points untouched by the unit, the positions in mm).
    Before, such a file (a tracker's x, y, z columns beside the images') read every camera
    row's pixel as (0, 0) at board point 0."""
    both = _beside_tracker(load_problem(PAIRS["ur5"][1]))
    save_measurements(both, tmp_path / "m.csv", position_unit="m")
    back = load_measurements(tmp_path / "m.csv", 6, ReadOptions(position_unit="m"), instruments=both.instruments)
    cams = both.camera_rows()
    assert cams.sum() > 100 and (~cams).sum() == 30
    np.testing.assert_allclose(back.position[cams], both.position[cams], rtol=1e-15)
    np.testing.assert_allclose(back.position[~cams], both.position[~cams], rtol=1e-14)
    assert np.array_equal(back.instrument, both.instrument)
    import csv

    rows = list(csv.DictReader(line for line in (tmp_path / "m.csv").open() if not line.startswith("#")))
    written = np.array([[float(r["u"]), float(r["v"])] for r in rows if r["u"]])
    assert np.array_equal(written, both.position[cams, :2])  # pixels, as they are
    tracker = np.array([[float(r[c]) for c in "xyz"] for r in rows if r["x"]])
    np.testing.assert_allclose(tracker * 1000.0, both.position[~cams], rtol=1e-14)  # metres


BOARD = "board = { columns = 9, rows = 6, square_mm = 30 }"

OPENCV = """%YAML:1.0
---
image_width: 1280
image_height: 960
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 9.0000000000000000e+02, 0., 640., 0., 9.05e+02, 480., 0., 0.,
       1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -1.0000000000000001e-01, 2.0e-02, 1.0e-03, -5.0e-04, 0. ]
"""

ROS = """image_width: 1280
image_height: 960
camera_name: wrist
camera_matrix:
  rows: 3
  cols: 3
  data: [900.0, 0.0, 640.0, 0.0, 905.0, 480.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.1, 0.02, 0.001, -0.0005, 0.0]
"""


@pytest.mark.parametrize("form", [OPENCV, ROS])
def test_the_command_line_calibrates_images_with_intrinsics_as_opencv_and_ros_write_them(tmp_path, form):
    """A pixels file in degrees with a comment line, the instruments file naming OpenCV's (or
    ROS's) intrinsics: the camera read as written, the arm calibrated through the command
    line's defaults, the file written; the file round-trips."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    data, _ = images(act, camera("fixed"), rng=np.random.default_rng(3))
    csv = tmp_path / "pixels.csv"
    save_measurements(data, csv, orientation=False, joint_unit="deg", comment="images of the board")
    (tmp_path / "camera.yaml").write_text(form)
    toml = tmp_path / "instruments.toml"
    toml.write_text(
        '[[instrument]]\nname = "cam"\nkind = "camera"\nmount = "fixed"\nnoise_px = 0.5\n'
        'intrinsics = "camera.yaml"\nboard = { columns = 9, rows = 6, square_mm = 30.0 }\n'
    )
    (inst,) = load_instruments(toml)
    assert inst.camera.matrix == (900.0, 905.0, 640.0, 480.0) and inst.camera.distortion == DISTORTION
    back = load_measurements(csv, 6, ReadOptions(joint_unit="deg"), instruments=(inst,))  # as it declares
    assert np.array_equal(back.position, data.position) and np.array_equal(back.instrument, data.instrument)
    out = tmp_path / "calibrated.toml"
    run = run_cli(
        "calibrate",
        "problems/ur5_nominal.toml",
        str(csv),
        "--instruments",
        str(toml),
        "--joint-unit",
        "deg",
        "--method",
        "constrained",
        "--output",
        str(out),
    )
    assert run.returncode == 0, run.stderr
    assert "verdict ok" in run.stdout and "px" in run.stdout and out.exists(), run.stdout


@pytest.mark.parametrize(
    ("cells", "words"),
    [
        ("cam,54,100,100", "board point 54 is not on the board"),
        ("cam,3,1300,100", "outside the 1280 x 960 image"),
        ("cam,3,nan,100", "is not finite"),
        ("cam,2.5,100,100", "not a board point's index"),
        ("cam,3,,100", "is not a number"),
    ],
)
def test_bad_pixel_rows_are_one_line_errors_naming_the_line(tmp_path, cells, words):
    """A point id not on the board, a pixel outside the image, a NaN, a fraction of a point,
    an empty cell: refused in one line naming the file, its line and the column, before any
    work."""
    toml = tmp_path / "i.toml"
    toml.write_text(
        '[[instrument]]\nname = "cam"\nkind = "camera"\nmount = "hand"\nmatrix = [900, 900, 640, 480]\n'
        "image_size = [1280, 960]\nboard = { columns = 9, rows = 6, square_mm = 30.0 }\n"
    )
    csv = tmp_path / "p.csv"
    csv.write_text(
        "# a comment\nq1,q2,q3,q4,q5,q6,instrument,point,u,v\n0,0,0,0,0,0,cam,0,10,10\n0,0,0,0,0,0," + cells + "\n"
    )
    out = tmp_path / "out.toml"
    r = run_cli("calibrate", "problems/ur5_nominal.toml", csv, "--instruments", toml, "--output", out)
    one_line_error(r, words, f"{csv}: line 4")
    assert not out.exists()


@pytest.mark.parametrize(
    ("entry", "words"),
    [
        (
            'mount = "wrist"\nmatrix = [900, 900, 640, 480]\nimage_size = [1280, 960]\n' + BOARD,
            "expected hand",
        ),
        (
            'mount = "hand"\nimage_size = [1280, 960]\nboard = { columns = 9, rows = 6, square_mm = 30 }',
            "matrix missing",
        ),
        ('mount = "hand"\nmatrix = [900, 900, 640, 480]\nimage_size = [1280, 960]', "give its board"),
        (
            'mount = "hand"\nmatrix = [-900, 900, 640, 480]\nimage_size = [1280, 960]\n' + BOARD,
            "fx, fy > 0",
        ),
        ('mount = "hand"\nintrinsics = "none.yaml"\nboard = { columns = 9, rows = 6, square_mm = 30 }', "cannot read"),
    ],
)
def test_bad_camera_entries_are_one_line_errors(tmp_path, entry, words):
    """A camera entry with a wrong mount, no matrix, no board, a negative focal length or a
    missing intrinsics file: one line naming the file and the instrument."""
    toml = tmp_path / "i.toml"
    toml.write_text(f'[[instrument]]\nname = "cam"\nkind = "camera"\n{entry}\n')
    csv = tmp_path / "p.csv"
    csv.write_text("q1,q2,q3,q4,q5,q6,instrument,point,u,v\n0,0,0,0,0,0,cam,0,10,10\n")
    r = run_cli("calibrate", "problems/ur5_nominal.toml", csv, "--instruments", toml, "--output", tmp_path / "o.toml")
    one_line_error(r, words, str(toml))


def test_identify_says_what_images_and_contacts_determine_and_names_the_fix(tmp_path):
    """``identify --data --instruments``: a camera's images determine every direction (the
    board's place held as the gauge, named); three unknown planes leave the robot's size
    open and name the fix (a known length); the same answers as the verdict's gate."""
    from tests.test_instruments import contact_data, instruments_about

    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    data, _ = images(act, camera("hand"), configurations=30)
    csv = tmp_path / "pixels.csv"
    save_measurements(data, csv, orientation=False)
    toml = tmp_path / "cam.toml"
    toml.write_text(
        '[[instrument]]\nname = "cam"\nkind = "camera"\nmount = "hand"\nnoise_px = 0.5\n'
        "matrix = [900, 905, 640, 480]\ndistortion = [-0.1, 0.02, 0.001, -0.0005, 0]\nimage_size = [1280, 960]\n"
        "board = { columns = 9, rows = 6, square_mm = 30.0 }\n"
    )
    r = run_cli("identify", "problems/ur5_nominal.toml", "--data", csv, "--instruments", toml)
    assert r.returncode == 0, r.stderr
    assert "24 of the 24 directions" in r.stdout and "a gauge" in r.stdout and "not determined" not in r.stdout
    planes = contact_data(act, instruments_about(act, "plane,plane,plane"))
    csv2 = tmp_path / "planes.csv"
    save_measurements(planes, csv2, orientation=False)
    toml2 = tmp_path / "planes.toml"
    toml2.write_text("".join(f'[[instrument]]\nname = "plane{k}"\nkind = "plane"\nnoise_mm = 0.01\n' for k in range(3)))
    r = run_cli("identify", "problems/ur5_nominal.toml", "--data", csv2, "--instruments", toml2)
    assert r.returncode == 0, r.stderr
    assert "not determined" in r.stdout and "give one length" in r.stdout, r.stdout
    one_line_error(run_cli("identify", "problems/ur5_nominal.toml", "--instruments", toml2), "name the data file")


@pytest.mark.parametrize("mount", ["hand", "fixed"])
def test_intrinsics_off_are_poor_fit_and_fitted_with_the_arm_are_recovered(mount):
    """The instruments file's intrinsics 2 % off in focal length, 6 px off in the principal
    point and with half the radial distortion: taken as known, the fit is not called good
    (poor-fit, or the relations rejected); fitted with the arm (``fit_intrinsics``), the arm
    is recovered to 1e-6 mm and the intrinsics to 1e-6 of the truth."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    inst = camera(mount)
    data, _ = images(act, inst)
    true = inst.camera.intrinsics
    wrong = inst.camera.with_intrinsics(
        true * np.r_[1.02, 0.985, 1, 1, 0.5, 1, 1, 1, 1] + np.r_[0, 0, 6, -4, 0, 0, 0, 0, 0]
    )
    for fit in (False, True):
        cam = dataclasses.replace(wrong, fit_intrinsics=fit)
        res = calibrate(nom, dataclasses.replace(data, instruments=(dataclasses.replace(inst, camera=cam),)), "free")
        if not fit:
            assert res.verdict in ("poor-fit", "relations-rejected"), res.message
            continue
        assert res.verdict in ("ok", "imprecise"), res.message
        assert aligned_error(act, res.robot) < 1e-6
        note = next(n for n in res.notes if "intrinsics fx, fy, cx, cy" in n)
        assert "(900.00, 905.00, 640.00, 480.00) px" in note and "(-0.10000, 0.02000, 0.00100, -0.00050" in note


def test_the_intrinsics_derivative_against_finite_differences():
    """The pixels' derivative by each of the nine intrinsics, against central differences."""
    from casadical.data.camera import intrinsics_derivative

    rng = np.random.default_rng(2)
    cam = camera("hand").camera
    x = np.column_stack([rng.uniform(-300, 300, (20, 2)), rng.uniform(400, 900, 20)])
    D = intrinsics_derivative(cam, x)
    for k in range(9):
        e = np.zeros(9)
        e[k] = 1e-6
        up = projected(cam.with_intrinsics(cam.intrinsics + e), x)[0]
        down = projected(cam.with_intrinsics(cam.intrinsics - e), x)[0]
        assert np.abs((up - down) / 2e-6 - D[:, :, k]).max() < 1e-6 * max(np.abs(D[:, :, k]).max(), 1.0)


def test_an_axis_along_a_coordinate_axis_keeps_its_normals_under_a_tiny_move():
    """The normals of an axis along y (two zero components, a tie) are the same after a move
    of 1e-8: they were swapped, which turned the held gauge coordinates into others and made
    an explicit fit's model, equal to the constrained one's to 3e-8, lose a direction."""
    from casadical.kinematics.lie import normals_of

    a = normals_of(np.array([0.0, 1.0, 0.0]))
    for tiny in ([1e-8, 0, 0], [2e-8, 0, 1e-8], [0, 0, 1e-9]):
        b = normals_of(np.array([0.0, 1.0, 0.0]) + tiny)
        assert np.abs(np.array(a) - np.array(b)).max() < 1e-7


def test_designed_images_calibrate_better_than_random_ones():
    """Fifteen images chosen by D-optimality among the candidates that see the board within
    60 degrees of the line of sight (345 of 6000 random configurations) against fifteen random
    ones of those: a larger log det, and the arm calibrated from noisy images (1 px, 6 draws)
    closer to the truth (measured: median largest error 0.49 mm designed, 1.63 mm random)."""
    from casadical.design import image_design_space, information, select

    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    inst = camera("hand", noise=1.0)
    motor = sample_configurations(nom, 6000, np.random.default_rng(2))
    fixed = nom.forward_kinematics(motor[:1])[0] @ transform_from_twist(np.r_[-120.0, -75.0, 600.0, 0, 0, 0])
    space = image_design_space(nom, motor, inst, fixed)
    designed = select(space, 15, "d")
    random = np.random.default_rng(0).choice(space.motor.shape[0], 15, replace=False)
    assert np.linalg.slogdet(information(space, designed))[1] > np.linalg.slogdet(information(space, random))[1]
    errors = {}
    for label, idx in (("designed", designed), ("random", random)):
        errors[label] = np.median(
            [
                aligned_error(
                    act,
                    calibrate(
                        nom,
                        simulate_images(act, space.motor[idx], inst, fixed, np.random.default_rng(50 + k), 1),
                        "free",
                    ).robot,
                )
                for k in range(6)
            ]
        )
    assert errors["designed"] < errors["random"], errors


def test_the_command_line_designs_a_cameras_images(tmp_path):
    """``casadical design --instruments --board-pose``: the candidates that see the board, the
    designed images written as configurations, their predicted error below random images'; a
    missing board pose and a malformed one are one-line errors."""
    from casadical.io.measurements import load_configurations
    from casadical.kinematics.lie import rotvec_from_rotation

    nom = load_problem("ur5_nominal")
    first = sample_configurations(nom, 1, np.random.default_rng(2))
    F = nom.forward_kinematics(first)[0] @ transform_from_twist(np.r_[-120.0, -75.0, 600.0, 0, 0, 0])
    pose = ",".join(f"{x:.6f}" for x in np.r_[F[:3, 3], np.degrees(rotvec_from_rotation(F[:3, :3]))])
    toml = tmp_path / "cam.toml"
    toml.write_text(
        '[[instrument]]\nname = "cam"\nkind = "camera"\nmount = "hand"\nnoise_px = 1.0\n'
        "matrix = [900, 905, 640, 480]\nimage_size = [1280, 960]\nboard = { columns = 9, rows = 6, square_mm = 30.0 }\n"
    )
    out = tmp_path / "images.csv"
    args = ("design", "problems/ur5_nominal.toml", "--poses", 15, "--candidates", 6000, "--instruments", toml)
    r = run_cli(*args, f"--board-pose={pose}", "--output", out, "--json")
    assert r.returncode == 0, r.stderr
    import json

    rep = json.loads(r.stdout)
    assert "see the board" in rep["candidates"]
    assert rep["predicted"]["median_mm"] < rep["random_predicted"]["median_mm"]
    assert load_configurations(out, 6).shape == (15, 6)
    one_line_error(run_cli(*args, "--output", out), "designed with both")
    one_line_error(run_cli(*args, "--board-pose", "1,2,3", "--output", out), "six finite numbers")
