"""The paper's figures (issue 20): residual clouds (start, optimum, LOOCV), the rig's frames
in 3-D, reprojections on the images; their listing in report.json; ``slrigid compare``'s
model-variation figure. Fast tests on small synthetic rigs; the shared datasets are slow."""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from slrigid.analysis import figdata as D
from slrigid.analysis import figures as F
from slrigid.analysis.compare import compare
from slrigid.analysis.report import find_loocv, report_from_outdir
from slrigid.cli import main
from slrigid.driver import calibrate
from slrigid.io.detect import parse_board
from slrigid.io.readers import load_observations, load_setup
from slrigid.sim.render import render_board
from slrigid.sim.synth import write_rig
from tests.conftest import REAL_DATASETS, SHARED

MAX_PNG = 300_000


def run(args, capsys) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    return code, cap.out, cap.err


def printed_rms(text: str) -> dict[str, str]:
    """The numbers printed as 'RMS X px per coordinate, Y px per point' (as printed)."""
    m = re.search(r"RMS ([0-9.e+-]+) px per coordinate, ([0-9.e+-]+) px per point", text)
    assert m, text
    return {"rms_px_per_coordinate": m.group(1), "rms_px_per_point": m.group(2)}


def same_to_printed_digits(printed: str, value: float) -> bool:
    """``value`` rounded to the significant digits of ``printed`` is ``printed``."""
    digits = len(re.sub(r"^0\.0*|\.", "", printed.split("e")[0]))
    return float(f"{value:.{digits}g}") == float(printed)


def colour_near(img: np.ndarray, xy, radius: int, want: str) -> int:
    """Pixels within ``radius`` of PNG point ``xy`` (column, row) of one colour (BGR image)."""
    x, y = (int(round(v)) for v in xy)
    patch = img[max(0, y - radius):y + radius + 1, max(0, x - radius):x + radius + 1].astype(int)
    b, g, r = patch[..., 0], patch[..., 1], patch[..., 2]
    mask = {"blue": (b > 150) & (b - r > 80) & (b - g > 60),
            "red": (r > 150) & (r - b > 80) & (r - g > 80),
            "green": (g > 120) & (g - r > 60) & (g - b > 60)}[want]
    return int(mask.sum())


# ---------------------------------------------------------------------- pieces
def test_convex_hull_contains_every_point_and_its_vertices_are_points():
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(1)
    for n in (3, 5, 40, 200):
        P = rng.normal(size=(n, 2)) * [3.0, 0.5]
        H = D.convex_hull(P)
        want = {tuple(p) for p in P[ConvexHull(P).vertices]}
        assert {tuple(h) for h in H} == want
        # counter-clockwise, every point on the inner side of every edge
        for a, b in zip(H, np.roll(H, -1, axis=0), strict=True):
            cross = (b[0] - a[0]) * (P[:, 1] - a[1]) - (b[1] - a[1]) * (P[:, 0] - a[0])
            assert np.all(cross >= -1e-12)
    line = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    assert len(D.convex_hull(line)) == 2  # collinear: the two ends


def test_obs_label():
    assert D.obs_label([3]) == "#3"
    assert D.obs_label([4, 3, 5]) == "#3-5"
    assert D.obs_label([0, 2]) == "#0,2"
    assert D.obs_label(list(range(0, 24, 2))) == "#0,2..22 (12)"


# ---------------------------------------------------------------------- report, synthetic
@pytest.fixture(scope="module")
def stereo_out(tmp_path_factory):
    """Synthetic stereo pair: calibrate, loocv (fast) into OUTDIR, report."""
    base = tmp_path_factory.mktemp("figs")
    d = write_rig("stereo_pair", base / "rig", seed=3, noise_px=0.1)
    out = base / "out"
    setup, obs = d / "setup.yaml", d / "observations.json"
    assert main(["calibrate", str(setup), str(obs), "-o", str(out)]) == 0
    assert main(["loocv", str(setup), str(obs), "-o", str(out), "--method", "fast", "--quiet"]) == 0
    assert main(["report", str(out)]) == 0
    return d, out


def test_report_writes_the_three_figures_and_lists_them(stereo_out):
    d, out = stereo_out
    rep = json.loads((out / "report.json").read_text())
    figs = rep["figures"]
    kinds = [f["figure"] for f in figs]
    obs = json.loads((d / "observations.json").read_text())
    n_cfg = len(obs["configurations"])
    assert kinds.count("residual_clouds") == 1 and kinds.count("frames3d") == 1
    assert kinds.count("reprojections") == n_cfg
    listed = {f["file"] for f in figs}
    for f in figs:
        path = out / f["file"]
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size < MAX_PNG
        assert f["shows"]
    # every PNG in OUTDIR is listed
    assert {p.name for p in out.glob("*.png")} == listed
    # the observation table: one row per observation, the figures' numbers
    n_obs = sum(len(c["observations"]) for c in obs["configurations"])
    assert [r["index"] for r in rep["observations"]] == list(range(n_obs))
    md = (out / "report.md").read_text()
    assert "## Observations" in md and "![residual_clouds](residual_clouds.png)" in md
    assert len(re.findall(r"^\| \d+ \| ", md, flags=re.M)) == n_obs
    rp = [f for f in figs if f["figure"] == "reprojections"]
    assert sorted(i for f in rp for i in f["observations"]) == list(range(n_obs))
    assert all(b == "blank" for f in rp for b in f["backgrounds"])  # synthetic: no images


def test_report_html_holds_the_same_figures(stereo_out):
    """Issue 20: the figures go into report.html too, the same bytes as the PNG files."""
    import base64

    _, out = stereo_out
    page = (out / "report.html").read_text(encoding="utf-8")
    rep = json.loads((out / "report.json").read_text())
    embedded = [base64.b64decode(m) for m in
                re.findall(r'src="data:image/png;base64,([^"]*)"', page)]
    files = [(out / f["file"]).read_bytes() for f in rep["figures"]]
    assert embedded == files  # every figure, in report.json's order
    for f in rep["figures"]:
        assert f"<code>{f['file']}</code>" in page


def test_cloud_rms_printed_equals_calibration_and_loocv_json(stereo_out):
    """Acceptance 1: the RMS printed on each panel equals calibration.json / loocv.json to
    the printed digits (report.json's record of the text, and the text on the drawn axes)."""
    _, out = stereo_out
    cal = json.loads((out / "calibration.json").read_text())["residuals"]["all"]
    lo = json.loads((out / "loocv.json").read_text())["pooled"]
    rep = json.loads((out / "report.json").read_text())
    panels = {p["kind"]: p for p in rep["figures"][0]["panels"]}
    # the text actually drawn (axes titles read back from matplotlib)
    result, _ = report_from_outdir(out)
    data, src = find_loocv(out, None, result)
    assert src == str(out / "loocv.json")
    (out / "again").mkdir()
    rf = F.write_report_figures(result, out / "again", loocv=data, loocv_source=src)
    drawn = {p["kind"]: p["title"] for p in rf.drawn["residual_clouds"]["rows"][0]}
    for kind, ref in (("optimum", cal), ("loocv", lo)):
        for text in (panels[kind]["printed"], drawn[kind]):
            got = printed_rms(text)
            for k, s in got.items():
                assert same_to_printed_digits(s, ref[k]), (kind, k, s, ref[k])
    assert "after kinematic estimation" in drawn["start"] and "px per point" in drawn["start"]
    # the start panel is the initial values: worse than the optimum here
    assert panels["start"]["rms_px_per_coordinate"] > panels["optimum"]["rms_px_per_coordinate"]


def test_loocv_panel_without_loocv_says_how_and_takes_loocv_dir(tmp_path, capsys):
    d = write_rig("stereo_pair", tmp_path / "rig", seed=5, noise_px=0.1)
    out, lodir = tmp_path / "out", tmp_path / "lo"
    setup, obs = d / "setup.yaml", d / "observations.json"
    assert run(["calibrate", setup, obs, "-o", out], capsys)[0] == 0
    assert run(["report", out], capsys)[0] == 0
    rep = json.loads((out / "report.json").read_text())
    panel = rep["figures"][0]["panels"][2]
    assert panel["kind"] == "loocv" and panel["n_points"] == 0
    assert "slrigid loocv" in panel["message"] and str(setup) in panel["message"]
    assert "--loocv" in panel["message"]
    # --loocv DIR: a loocv.json written elsewhere
    assert run(["loocv", setup, obs, "-o", lodir, "--method", "fast", "--quiet"], capsys)[0] == 0
    assert run(["report", out, "--force", "--loocv", lodir], capsys)[0] == 0
    rep = json.loads((out / "report.json").read_text())
    panel = rep["figures"][0]["panels"][2]
    pooled = json.loads((lodir / "loocv.json").read_text())["pooled"]
    assert panel["n_points"] == pooled["n_points"] and panel["source"].startswith(str(lodir))
    assert panel["rms_px_per_coordinate"] == pytest.approx(pooled["rms_px_per_coordinate"], rel=1e-12)
    # a loocv.json of other data: refused when given, skipped with a warning when found
    other = write_rig("stereo_pair", tmp_path / "rig2", seed=6, noise_px=0.1)
    bad = tmp_path / "bad"
    assert run(["loocv", other / "setup.yaml", other / "observations.json", "-o", bad, "--method",
                "fast", "--quiet"], capsys)[0] == 0
    code, _, err = run(["report", out, "--force", "--loocv", bad / "loocv.json"], capsys)
    assert code == 2 and "not the LOOCV of this calibration" in err
    code, _, err = run(["report", out, "--force", "--loocv", tmp_path / "nowhere"], capsys)
    assert code == 2 and "no loocv.json" in err
    shutil.copy(bad / "loocv.json", out / "loocv.json")
    code, _, err = run(["report", out, "--force"], capsys)
    assert code == 0 and "warning" in err and "LOOCV panel left empty" in err


def test_reprojection_names_from_hostile_configuration_ids_stay_inside(tmp_path, capsys):
    """Issue 20 point 4: figure files never named from user text alone: configuration ids
    with ``/`` or ``..`` give safe names in OUTDIR, listed in report.json."""
    d = write_rig("stereo_pair", tmp_path / "rig", seed=3, noise_px=0.1)
    obs = json.loads((d / "observations.json").read_text())
    for k, cfg in enumerate(obs["configurations"]):
        cfg["id"] = f"../../evil/{k}" if k % 2 else f"/abs/c {k}"
    (d / "observations.json").write_text(json.dumps(obs))
    out = tmp_path / "work" / "out"
    assert run(["calibrate", d / "setup.yaml", d / "observations.json", "-o", out], capsys)[0] == 0
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert run(["report", out], capsys)[0] == 0
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    new = [p for p in after if p not in before]
    assert new and all(p.parent == Path("work/out") for p in new), new
    rep = json.loads((out / "report.json").read_text())
    rp = [f for f in rep["figures"] if f["figure"] == "reprojections"]
    assert [f["configuration"] for f in rp] == [c["id"] for c in obs["configurations"]]
    for f in rp:
        assert "/" not in f["file"] and not f["file"].startswith(".") and (out / f["file"]).is_file()
        assert re.fullmatch(r"reprojections_\d{3}_[A-Za-z0-9._-]+\.png", f["file"]), f["file"]


def test_existing_reprojection_figure_refused_without_force(stereo_out, tmp_path, capsys):
    """A reprojection figure of an earlier report is not overwritten without --force, and
    nothing of the new report is written (all or none)."""
    _, src = stereo_out
    out = tmp_path / "out"
    out.mkdir()
    shutil.copy(src / "calibration.json", out / "calibration.json")
    rep = json.loads((src / "report.json").read_text())
    name = next(f["file"] for f in rep["figures"] if f["figure"] == "reprojections")
    (out / name).write_bytes(b"mine")
    code, stdout, err = run(["report", out], capsys)
    assert code == 2 and name in err and "--force" in err and "wrote" not in stdout
    assert sorted(p.name for p in out.iterdir()) == sorted(["calibration.json", name])
    assert (out / name).read_bytes() == b"mine"
    assert run(["report", out, "--force"], capsys)[0] == 0
    assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------- frames in 3-D
@pytest.fixture(scope="module")
def gantry_result(tmp_path_factory):
    d = write_rig("spherical_gantry", tmp_path_factory.mktemp("g") / "rig", seed=2, noise_px=0.1)
    s = load_setup(d / "setup.yaml")
    return calibrate(s, load_observations(d / "observations.json", s))


def _sphere_checks(result, tmp_path):
    scene = D.frame_scene(result, "world")
    drawn = F.draw_frames3d([scene, D.frame_scene(result, "camera")], tmp_path / "f.png")
    C = drawn["views"][0]["camera_centres"]
    n_cfg = len({r.config for r in result.problem.refs})
    assert len(C) == n_cfg  # the camera moves: one frame per configuration
    c, r, rms = D.fit_sphere(C)
    board = scene.targets()
    assert len(board) == 1 and board[0].label == f"#0-{n_cfg - 1}"  # rigid: drawn once
    centre = board[0].points.mean(axis=0)
    return c, r, rms, centre, drawn


def test_gantry_camera_centres_lie_on_a_sphere_around_the_board(gantry_result, tmp_path):
    """Acceptance 2 (synthetic): fitted sphere RMS distance < 1 % of its radius, board near
    its centre; the camera-centred view holds the camera once and the board per pose."""
    c, r, rms, board, drawn = _sphere_checks(gantry_result, tmp_path)
    assert rms < 0.01 * r, (rms, r)
    assert np.linalg.norm(board - c) < 0.1 * r
    cam_view = drawn["views"][1]
    assert len(cam_view["camera_centres"]) == 1
    assert np.allclose(cam_view["camera_centres"][0], 0.0, atol=1e-9)
    assert cam_view["n_labels"] == 3 * cam_view["n_frames"]


def test_stereo_baseline_drawn_equals_calibrated(tmp_path):
    d = write_rig("stereo_pair", tmp_path / "rig", seed=3, noise_px=0.1)
    s = load_setup(d / "setup.yaml")
    result = calibrate(s, load_observations(d / "observations.json", s))
    scene = D.frame_scene(result, "world")
    drawn = F.draw_frames3d([scene], tmp_path / "f.png")["views"][0]
    names, C = drawn["camera_names"], drawn["camera_centres"]
    assert sorted(names) == ["camera1", "camera2"]  # each rigid camera drawn once
    base = np.linalg.norm(C[names.index("camera2")] - C[names.index("camera1")])
    fr = result.to_dict()["frames"]  # calibration.json: camera1 fixed at the world origin
    assert fr["camera1"]["joint"] == "fixed"
    assert base == pytest.approx(np.linalg.norm(fr["camera2"]["pose"]["t"]), rel=1e-12)
    # the casual board: one frame per configuration, labelled with its two observations
    n_cfg = len(result.problem.obs.configurations)
    tg = scene.targets()
    assert len(tg) == n_cfg and all(len(f.observations) == 2 for f in tg)
    # target origin at its first point, camera origin at its centre
    ob = result.problem.obs.configurations[0].observations[0]
    T = result.world_T("board", 0)
    assert np.allclose(tg[0].origin, T[:3, :3] @ ob.target_points[0] + T[:3, 3])
    assert np.allclose(scene.cameras()[0].origin, result.world_T("camera1", 0)[:3, 3])


# ---------------------------------------------------------------------- reprojections
K_TRUE = np.array([310.0, 308.0, 0.0, 161.2, 119.1, -0.2, 0.05, 0.0, 0.0])
SIZE = (320, 240)
BOARD = "chessboard:7x5:0.03"
MONO = """format: slrigid-setup/1
name: mono
unit: m
frames:
  - {name: camera, parent: world, joint: fixed}
  - {name: board, parent: world, joint: casual}
cameras:
  - {name: camera, frame: camera, image_size: [320, 240], fix: [s, p1, p2]}
targets:
  - {name: board, frame: board}
"""


@pytest.fixture(scope="module")
def detected(tmp_path_factory):
    """Rendered board images -> slrigid detect -> calibrate: a dataset whose observations
    name their images (relative to IMAGES_DIR)."""
    from scipy.spatial.transform import Rotation

    base = tmp_path_factory.mktemp("detect")
    spec = parse_board(BOARD)
    rng = np.random.default_rng(7)
    centre = spec.target_points().mean(axis=0)
    (base / "images" / "camera").mkdir(parents=True)
    for i in range(5):
        R = Rotation.from_euler("xyz", [*rng.uniform(-30, 30, 2), rng.uniform(-15, 15)],
                                degrees=True).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02),
                             0.42 * rng.uniform(0.9, 1.1)]) - R @ centre
        img = render_board(K_TRUE, SIZE, T, spec, supersample=1, px_per_square=48, rng=rng)
        cv2.imwrite(str(base / "images" / "camera" / f"c{i:02d}.png"), img)
    (base / "setup.yaml").write_text(MONO)
    assert main(["detect", str(base / "setup.yaml"), str(base / "images"), "-o",
                 str(base / "obs.json"), "--board", BOARD, "--quiet"]) == 0
    out = base / "out"
    assert main(["calibrate", str(base / "setup.yaml"), str(base / "obs.json"), "-o", str(out)]) == 0
    return base, out


def test_reprojections_on_detected_images(detected, capsys):
    """Acceptance 3: every observed corner and its reprojection drawn on its image; the PNG
    read back has the markers' colours at two known corners."""
    base, out = detected
    assert run(["report", out, "--images", base / "images"], capsys)[0] == 0
    rep = json.loads((out / "report.json").read_text())
    rp = [f for f in rep["figures"] if f["figure"] == "reprojections"]
    assert len(rp) == 5 and all(f["backgrounds"] == ["image"] for f in rp)
    assert rp[0]["images"] == ["camera/c00.png"]
    result, _ = report_from_outdir(out)
    figs = D.reprojection_data(result, [base / "images"])
    obs = json.loads((base / "obs.json").read_text())
    for fd in figs:
        path = out / f"check_{fd.config}.png"
        drawn = F.draw_reprojections(fd, path)
        (im,) = drawn["images"]
        ob = obs["configurations"][fd.config]["observations"][0]
        assert im["background"] == "image" and im["path"].endswith(ob["image"])
        # every observed corner, and its reprojection, is drawn
        assert np.array_equal(im["observed"], np.asarray(ob["image_points"]))
        assert im["predicted"].shape == im["observed"].shape
        assert np.all(np.hypot(*(im["predicted"] - im["observed"]).T) < 1.0)
        png = cv2.imread(str(path))
        assert png.shape[:2] == drawn["size_px"][::-1]
        for k in (0, len(im["observed"]) - 1):  # two known corners: the first and the last
            xy = im["observed_png"][k]
            assert colour_near(png, xy, 5, "blue") > 3, (fd.config, k)
            assert colour_near(png, xy, 3, "red") > 2, (fd.config, k)
        # away from the board (the image's top-left pixels) nothing is marked
        assert np.min(np.hypot(*(im["observed"] - 3.0).T)) > 20
        x0, y0 = im["origin_png"]
        assert colour_near(png, (x0 + 3, y0 + 3), 3, "blue") == 0
        assert colour_near(png, (x0 + 3, y0 + 3), 3, "red") == 0
    # without the images: a blank frame of the image size, corners still drawn
    assert run(["report", out, "--force"], capsys)[0] == 0
    rep = json.loads((out / "report.json").read_text())
    assert all(f["backgrounds"] == ["blank"] for f in rep["figures"] if f["figure"] == "reprojections")
    fd = D.reprojection_data(result, [])[0]
    drawn = F.draw_reprojections(fd, out / "blank.png")
    png = cv2.imread(str(out / "blank.png"))
    xy = drawn["images"][0]["observed_png"][0]
    assert colour_near(png, xy, 5, "blue") > 3 and colour_near(png, xy, 3, "red") > 2


def test_other_camera_inside_the_image_is_marked(tmp_path):
    """Facing devices: each camera sees the other device, so the other camera projects into
    its image (the paper's green diamond)."""
    d = write_rig("facing_devices", tmp_path / "rig", seed=1, noise_px=0.1)
    s = load_setup(d / "setup.yaml")
    result = calibrate(s, load_observations(d / "observations.json", s))
    figs = D.reprojection_data(result)
    marked = [(fd, im) for fd in figs for im in fd.images if im.others]
    assert marked, "no other camera inside any image"
    fd, im = marked[0]
    name, uv = im.others[0]
    assert name != im.camera
    W, H = im.size
    assert -0.5 <= uv[0] <= W - 0.5 and -0.5 <= uv[1] <= H - 0.5
    drawn = F.draw_reprojections(fd, tmp_path / "r.png")
    d_im = next(x for x in drawn["images"] if x["index"] == im.index)
    png = cv2.imread(str(tmp_path / "r.png"))
    assert colour_near(png, d_im["others"][0][2], 3, "green") > 5


# ---------------------------------------------------------------------- compare
def test_compare_draws_one_row_per_variant(tmp_path):
    d = write_rig("two_arm_gantry", tmp_path / "rig", seed=1, noise_px=0.1)
    s = load_setup(d / "setup.yaml")
    obs = load_observations(d / "observations.json", s)
    cmp_ = compare(s, obs, method="fast", progress=False)
    drawn = cmp_.clouds_plot(tmp_path / "c.png")
    rows = drawn["rows"]
    assert len(rows) == len(cmp_.rows) == 3
    for row, tab in zip(rows, cmp_.table, strict=True):
        assert [p["kind"] for p in row] == ["optimum", "loocv"]
        got = printed_rms(row[0]["title"])
        assert same_to_printed_digits(got["rms_px_per_coordinate"], tab["residual_rms_px_per_coordinate"])
        got = printed_rms(row[1]["title"])
        assert same_to_printed_digits(got["rms_px_per_coordinate"], tab["loocv_rms_px_per_coordinate"])
    assert (tmp_path / "c.png").stat().st_size < MAX_PNG


# ---------------------------------------------------------------------- shared datasets
@pytest.fixture(scope="module")
def shared_outs(tmp_path_factory):
    if not SHARED.is_dir():
        pytest.skip(f"shared datasets not found at {SHARED} (CI lays ../shared beside the checkout)")
    base = tmp_path_factory.mktemp("shared")
    outs = {}
    for name in REAL_DATASETS:
        d = SHARED / name
        out = base / name
        args = [str(d / "setup.yaml"), str(d / "observations.json"), "-o", str(out)]
        assert main(["calibrate", *args]) == 0
        assert main(["loocv", *args, "--quiet"]) == 0
        assert main(["report", str(out)]) == 0
        outs[name] = out
    return outs


@pytest.mark.slow
@pytest.mark.parametrize("name", REAL_DATASETS)
def test_shared_dataset_figures(shared_outs, name):
    """Acceptance 1: loocv then report writes the three figures; their RMS as printed equals
    calibration.json and loocv.json; every PNG under 300 KB."""
    out = shared_outs[name]
    rep = json.loads((out / "report.json").read_text())
    kinds = {f["figure"] for f in rep["figures"]}
    assert {"residual_clouds", "frames3d", "reprojections"} <= kinds
    for f in rep["figures"]:
        assert (out / f["file"]).stat().st_size < MAX_PNG, f["file"]
    cal = json.loads((out / "calibration.json").read_text())["residuals"]["all"]
    lo = json.loads((out / "loocv.json").read_text())["pooled"]
    panels = {p["kind"]: p for p in rep["figures"][0]["panels"]}
    for kind, ref in (("optimum", cal), ("loocv", lo)):
        for k, s in printed_rms(panels[kind]["printed"]).items():
            assert same_to_printed_digits(s, ref[k]), (name, kind, k, s, ref[k])


@pytest.mark.slow
def test_shared_spherical_gantry_sphere_and_stereo_baseline(shared_outs, tmp_path):
    """Acceptance 2 on the real data."""
    result, _ = report_from_outdir(shared_outs["spherical_gantry"])
    c, r, rms, board, _ = _sphere_checks(result, tmp_path)
    print(f"spherical gantry: radius {r:.4g} mm, RMS distance {rms:.3g} mm ({rms / r:.2%}), "
          f"board centre {np.linalg.norm(board - c):.3g} mm from the sphere's centre")
    assert rms < 0.01 * r and np.linalg.norm(board - c) < 0.1 * r
    out = shared_outs["stereo_pair"]
    result, _ = report_from_outdir(out)
    drawn = F.draw_frames3d([D.frame_scene(result, "world")], tmp_path / "s.png")["views"][0]
    names, C = drawn["camera_names"], drawn["camera_centres"]
    base = np.linalg.norm(C[names.index("camera2")] - C[names.index("camera1")])
    t = json.loads((out / "calibration.json").read_text())["frames"]["camera2"]["pose"]["t"]
    print(f"stereo pair: baseline drawn {base:.6g} inch, calibrated {np.linalg.norm(t):.6g}")
    assert base == pytest.approx(np.linalg.norm(t), rel=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["two_arm_gantry", "ladybug"])
def test_shared_all_figures_under_10_s(shared_outs, name, tmp_path):
    """Acceptance 5: all figures of the largest datasets (most corners: two-arm gantry; most
    observations: ladybug) in under 10 s (the re-solve not counted)."""
    out = shared_outs[name]
    result, _ = report_from_outdir(out)
    data, src = find_loocv(out, None, result)
    t0 = time.perf_counter()
    rf = F.write_report_figures(result, tmp_path, loocv=data, loocv_source=src)
    dt = time.perf_counter() - t0
    print(f"{name}: {len(rf.paths)} figures in {dt:.2f} s")
    assert dt < 10.0


@pytest.mark.slow
def test_shared_two_arm_compare_draws_three_variants(shared_dir, tmp_path, capsys):
    """Acceptance 4: ``slrigid compare`` on the two-arm gantry draws the three variants' rows."""
    d = shared_dir / "two_arm_gantry"
    code, outp, _ = run(["compare", d / "setup.yaml", d / "observations.json", "-o", tmp_path,
                         "--method", "fast", "--quiet"], capsys)
    assert code == 0 and (tmp_path / "compare_clouds.png").stat().st_size < MAX_PNG
    s = load_setup(d / "setup.yaml")
    cmp_ = compare(s, load_observations(d / "observations.json", s), method="fast", progress=False)
    rows = cmp_.clouds_plot(tmp_path / "c.png")["rows"]
    assert len(rows) == 3 and all(len(r) == 2 and not any(p["limit"] is None for p in r) for r in rows)
    worst = max(rows, key=lambda r: r[0]["stats"]["rms_px_per_coordinate"])
    assert worst is rows[2]  # perpendicular_both fits worst (~25 px vs ~0.19 px)


def test_png_helpers_are_under_analysis(tmp_path):
    """Every figure goes through plots.save_figure / save_image (the one swap point)."""
    src = Path(F.__file__).read_text() + Path(D.__file__).read_text()
    assert "savefig(" not in src and "imwrite(" not in src and "write_bytes(" not in src
