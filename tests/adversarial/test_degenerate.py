"""Adversarial family 3, degenerate data: what the data cannot determine, malformed numbers,
and inputs that are wrong in a way a solve would hide (issue 18, classes 2, 4 and 5).

- **Degenerate inputs** (:data:`CASES`): one image, a camera seen once, collinear or identical
  corners, zero observations, duplicate ids and names, missing cameras and targets, NaN and
  inf in every numeric field, huge numbers, bad image sizes and joints. Each goes through
  ``calibrate`` and ``check --json``: the exit code is the expected one, a refusal names what
  is wrong (a key word), and whatever check calls undetermined calibrate refuses with the
  same words (acceptance 3).
- **Wrong but solvable inputs**: a wrong square size in one camera or in some
  configurations, boards seen flipped by 180 degrees, one gross outlier under a robust loss:
  exit 0 without a word is a silent wrong answer; the suspects must be named.
- **Malformed calibration.json** for ``export`` (every format) and ``report``: refused naming
  the key, never a traceback, never NaN written out.
- **detect** on images without a board, broken and absurdly large images, bad ``--board``
  and ``--measured``, symlinked camera folders; **synth** with absurd noise.
"""

from __future__ import annotations

import json
import math
import re
import struct
import zlib

import numpy as np
import pytest
import yaml
from harness import (
    Sandbox,
    assert_agree,
    assert_clean,
    deep,
    detect_setup,
    limits,
    load_json,
    put_images,
    run_cli,
    run_sub,
    write_inputs,
    write_obs,
    write_setup,
)
from writers import relocate

GiB = 1 << 30


# --------------------------------------------------------------------------- edits
def _all_obs(obs):
    for cfg in obs["configurations"]:
        yield from cfg["observations"]


def _cam_obs(obs, camera):
    return [ob for ob in _all_obs(obs) if ob["camera"] == camera]


def _keep_points(ob, mask):
    ob["image_points"] = [p for p, m in zip(ob["image_points"], mask, strict=True) if m]
    ob["target_points"] = [p for p, m in zip(ob["target_points"], mask, strict=True) if m]


def _first_row(ob):
    y0 = ob["target_points"][0][1]
    _keep_points(ob, [abs(p[1] - y0) < 1e-12 for p in ob["target_points"]])


def e_one_image(s, o):
    o["configurations"] = o["configurations"][:1]


def e_camera_seen_once(s, o):
    for cfg in o["configurations"][1:]:
        cfg["observations"] = [ob for ob in cfg["observations"] if ob["camera"] != "camera2"]


def e_fx_zero(s, o):
    o["cameras"]["camera2"]["initial"]["fx"] = 0.0


def e_fx_negative(s, o):
    o["cameras"]["camera2"]["initial"]["fx"] = -3000.0


def e_collinear_all(s, o):
    for ob in _all_obs(o):
        _first_row(ob)


def e_collinear_one_camera(s, o):
    for ob in _cam_obs(o, "camera2"):
        _first_row(ob)


def e_identical_image_points(s, o):
    for ob in _all_obs(o):
        ob["image_points"] = [[640.0, 480.0]] * len(ob["image_points"])


def e_identical_target_points(s, o):
    for ob in _all_obs(o):
        ob["target_points"] = [[1.0, 1.0, 0.0]] * len(ob["target_points"])


def e_three_points(s, o):
    for ob in _all_obs(o):
        _keep_points(ob, [i < 3 for i in range(len(ob["image_points"]))])


def e_no_configurations(s, o):
    o["configurations"] = []


def e_empty_configurations(s, o):
    for cfg in o["configurations"]:
        cfg["observations"] = []


def e_empty_points(s, o):
    ob = o["configurations"][0]["observations"][0]
    ob["image_points"], ob["target_points"] = [], []


def e_length_mismatch(s, o):
    o["configurations"][1]["observations"][0]["image_points"].pop()


def e_duplicate_config_id(s, o):
    o["configurations"][2]["id"] = o["configurations"][1]["id"]


def e_duplicate_camera_name(s, o):
    s["cameras"][1]["name"] = s["cameras"][0]["name"]


def e_duplicate_frame_name(s, o):
    s["frames"].append(deep(s["frames"][1]))


def e_duplicate_target_name(s, o):
    s["targets"].append(deep(s["targets"][0]))


def e_missing_camera(s, o):
    o["configurations"][1]["observations"][0]["camera"] = "ghost"


def e_camera_never_seen(s, o):
    for cfg in o["configurations"]:
        cfg["observations"] = [ob for ob in cfg["observations"] if ob["camera"] != "camera2"]
    del o["cameras"]["camera2"]


def e_extra_camera_in_obs(s, o):
    o["cameras"]["ghost"] = deep(o["cameras"]["camera1"])


def e_missing_target(s, o):
    o["configurations"][0]["observations"][0]["target"] = "ghost_board"


def e_unknown_parent(s, o):
    s["frames"][1]["parent"] = "nowhere"


def e_cycle(s, o):
    s["frames"][1]["parent"] = "board"
    s["frames"][2]["parent"] = "camera2"


def e_camera_frame_missing(s, o):
    s["cameras"][1]["frame"] = "nowhere"


def e_identical_views(s, o):
    first = o["configurations"][0]
    o["configurations"] = [dict(deep(first), id=f"same{i}") for i in range(4)]


def _set_point(value):
    def edit(s, o):
        o["configurations"][1]["observations"][0]["image_points"][5][0] = value
    return edit


def _set_target_point(value):
    def edit(s, o):
        o["configurations"][1]["observations"][0]["target_points"][5][2] = value
    return edit


def _set_initial(key, value):
    def edit(s, o):
        o["cameras"]["camera1"]["initial"][key] = value
    return edit


def _set_pose_t(value):
    def edit(s, o):
        o["configurations"][0]["observations"][0]["initial_pose"]["t"][2] = value
    return edit


def _set_pose_R(value):
    def edit(s, o):
        o["configurations"][0]["observations"][0]["initial_pose"]["R"][0][0] = value
    return edit


def _set_obs_size(value):
    def edit(s, o):
        o["cameras"]["camera1"]["image_size"] = value
    return edit


def _set_setup_size(value):
    def edit(s, o):
        s["cameras"][0]["image_size"] = value
    return edit


def _measured(value, frame="base_rotation", config=3):
    def edit(s, o):
        o["configurations"][config]["measured"][frame] = value
    return edit


def e_measured_missing(s, o):
    del o["configurations"][3]["measured"]["base_rotation"]


def e_measured_constant(s, o):
    """The measured values say the arm never moves; the images say it does (lying data)."""
    for cfg in o["configurations"]:
        cfg["measured"]["arm_rotation"] = -35.0


def e_joint_at_one_value(s, o):
    """Only the configurations with the arm at -35 deg: consistent data, a joint that never
    moves (its axis placement is fixed by convention; both commands say so)."""
    o["configurations"] = [c for c in o["configurations"] if c["measured"]["arm_rotation"] == -35.0]


def _joint(frame_index, **joint):
    def edit(s, o):
        s["frames"][frame_index]["joint"].update(joint)
    return edit


def _setup_key(path, value):
    def edit(s, o):
        d = s
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
    return edit


def e_scaled_rotation(s, o):
    R = o["configurations"][0]["observations"][0]["initial_pose"]["R"]
    o["configurations"][0]["observations"][0]["initial_pose"]["R"] = [[2 * x for x in r] for r in R]


def e_corners_outside(s, o):
    ob = o["configurations"][1]["observations"][0]
    ob["image_points"] = [[u - 5000.0, v] for u, v in ob["image_points"]]


def e_three_coords(s, o):
    ob = o["configurations"][1]["observations"][0]
    ob["image_points"] = [[u, v, 1.0] for u, v in ob["image_points"]]


def e_string_coords(s, o):
    o["configurations"][1]["observations"][0]["image_points"][0] = ["1.0", "2.0"]


def e_null_camera(s, o):
    o["cameras"]["camera1"] = None


def e_bad_format(s, o):
    o["format"] = "slrigid-observations/2"


def e_bad_setup_format(s, o):
    s["format"] = "slrigid-setup/9"


def e_unknown_model(s, o):
    s["cameras"][0]["model"] = "Pinhole9000"


def e_unknown_fix(s, o):
    s["cameras"][0]["fix"] = ["s", "k9"]


def e_variant_unknown_frame(s, o):
    s["variants"] = {"loose": {"nowhere": "rigid"}}


def e_variant_bad_joint(s, o):
    s["variants"] = {"loose": {"camera2": "wobbly"}}


def e_duplicate_observation(s, o):
    cfg = o["configurations"][1]
    cfg["observations"].append(deep(cfg["observations"][0]))


def e_many_identical_corners_one_obs(s, o):
    ob = o["configurations"][2]["observations"][1]
    ob["target_points"] = [ob["target_points"][0]] * len(ob["target_points"])


def _raw_point(literal):
    """An image point written as ``literal`` in the observations text (1e999, NaN, ...)."""
    def edit(s, o):
        o["configurations"][1]["observations"][0]["image_points"][5][0] = 12345.678
        text = json.dumps(o)
        assert text.count("12345.678") == 1
        return s, text.replace("12345.678", literal)
    return edit


NAN, INF = float("nan"), float("inf")
U = "undetermined|needs|not determined|degenerate|cannot"
NUM = "NaN|nan|finite|inf|number"


class Case:
    """``codes``: the exit codes ``calibrate`` may give; ``words``: a regex the message of a
    refusal must match; ``always``: the commands ("calibrate", "check") whose output must
    match ``words`` on a success too (a warning or note that says it).

    ``check`` exits 2 whenever 0 is not in ``codes``, unless ``determined``: the data determine
    every unknown (``check`` passes) but are inconsistent or degenerate in a way only the
    solve can find, so ``calibrate`` fails (exit 1) or refuses; either way acceptance 3 holds
    (:func:`harness.assert_agree`)."""

    def __init__(self, rig, edit, codes=(2,), words=None, variant=None, always=(),
                 determined=False):
        self.rig, self.edit = rig, edit
        self.codes = (codes,) if isinstance(codes, int) else tuple(codes)
        self.words, self.variant, self.always = words, variant, tuple(always)
        self.determined = determined

    def inputs(self, rigs):
        s, o = deep(rigs[self.rig][0]), deep(rigs[self.rig][1])
        out = self.edit(s, o)
        return out if out is not None else (s, o)


CASES: dict[str, Case] = {
    # what the data cannot determine
    "one-image-mono": Case("mono", e_one_image, 2, U),
    "one-image-stereo": Case("stereo", e_one_image, 2, U),
    "camera-seen-once": Case("stereo", e_camera_seen_once, 2, "camera2"),
    "identical-views": Case("mono", e_identical_views, 2, U),
    "camera-never-seen": Case("stereo", e_camera_never_seen, 2, "camera2"),
    "three-points": Case("stereo", e_three_points, 2, None),
    # measured values that contradict the images: check passes, the solve cannot fit them
    "measured-constant": Case("gantry", e_measured_constant, (1, 2), "arm_rotation",
                              determined=True),
    "joint-at-one-value": Case("gantry", e_joint_at_one_value, 0, "arm_rotation",
                               always=("calibrate", "check")),
    # hints that are not numbers a camera can have
    "fx-zero": Case("stereo", e_fx_zero, 2, None),
    "fx-negative": Case("stereo", e_fx_negative, (0, 2), "fx"),
    # geometry
    "collinear-all": Case("stereo", e_collinear_all, 2, "collinear"),
    # camera2 sees lines only, but at 4 board poses fixed by camera1: may be solvable
    # (check reports what is undetermined only: its pass need not mention the lines)
    "collinear-one-camera": Case("stereo", e_collinear_one_camera, (0, 2), "collinear",
                                 always=("calibrate",)),
    # every corner at one pixel: the file's hints start a solve whose focal length collapses
    "identical-image-points": Case("stereo", e_identical_image_points, (1, 2),
                                   "focal length|coincide", determined=True),
    "identical-target-points": Case("stereo", e_identical_target_points, 2, None),
    # one view's target points coincide; the other views determine everything, no fit
    "identical-target-points-one-obs": Case("stereo", e_many_identical_corners_one_obs, (1, 2),
                                            "coincide", determined=True),
    # empty
    "no-configurations": Case("stereo", e_no_configurations, 2, "configuration|observation"),
    "empty-configurations": Case("stereo", e_empty_configurations, 2, "observation|camera"),
    "empty-points": Case("stereo", e_empty_points, (0, 2), "image_points|point"),
    "length-mismatch": Case("stereo", e_length_mismatch, 2, "image_points|target_points"),
    # names
    "duplicate-config-id": Case("stereo", e_duplicate_config_id, 2, "c01|duplicate|twice"),
    "duplicate-camera": Case("stereo", e_duplicate_camera_name, 2, "camera1|duplicate|twice"),
    "duplicate-frame": Case("stereo", e_duplicate_frame_name, 2, "camera2|duplicate|twice"),
    "duplicate-target": Case("stereo", e_duplicate_target_name, 2, "board|duplicate|twice"),
    "duplicate-observation": Case("stereo", e_duplicate_observation, (0, 2), None),
    "missing-camera": Case("stereo", e_missing_camera, 2, "ghost"),
    "extra-camera-in-obs": Case("stereo", e_extra_camera_in_obs, (0, 2), "ghost"),
    "missing-target": Case("stereo", e_missing_target, 2, "ghost_board"),
    "unknown-parent": Case("stereo", e_unknown_parent, 2, "nowhere"),
    "frame-cycle": Case("stereo", e_cycle, 2, "cycle|loop|parent|board|camera2"),
    "camera-frame-missing": Case("stereo", e_camera_frame_missing, 2, "nowhere"),
    "variant-unknown-frame": Case("stereo", e_variant_unknown_frame, 2, "nowhere", "loose"),
    "variant-bad-joint": Case("stereo", e_variant_bad_joint, 2, "wobbly|joint", "loose"),
    "bad-format": Case("stereo", e_bad_format, 2, "format"),
    "bad-setup-format": Case("stereo", e_bad_setup_format, 2, "format"),
    "unknown-model": Case("stereo", e_unknown_model, 2, "Pinhole9000|model"),
    "unknown-fix": Case("stereo", e_unknown_fix, 2, "k9|fix"),
    # NaN and inf everywhere
    "nan-image-point": Case("stereo", _set_point(NAN), 2, NUM + "|image_points"),
    "inf-image-point": Case("stereo", _set_point(INF), 2, NUM + "|image_points"),
    "neg-inf-image-point": Case("stereo", _set_point(-INF), 2, NUM + "|image_points"),
    "overflow-literal": Case("stereo", _raw_point("1e999"), 2, NUM + "|image_points"),
    "nan-literal": Case("stereo", _raw_point("NaN"), 2, NUM + "|image_points"),
    "minus-infinity-literal": Case("stereo", _raw_point("-Infinity"), 2, NUM + "|image_points"),
    "nan-target-point": Case("stereo", _set_target_point(NAN), 2, NUM + "|target_points"),
    "inf-target-point": Case("stereo", _set_target_point(INF), 2, NUM + "|target_points"),
    "nan-fx": Case("stereo", _set_initial("fx", NAN), 2, NUM + "|fx"),
    "inf-k1": Case("stereo", _set_initial("k1", INF), 2, NUM + "|k1"),
    "nan-pose-t": Case("stereo", _set_pose_t(NAN), 2, NUM + "|initial_pose"),
    "nan-pose-R": Case("stereo", _set_pose_R(NAN), 2, NUM + "|initial_pose|R"),
    "nan-image-size-obs": Case("stereo", _set_obs_size([NAN, 960]), 2, NUM + "|image_size"),
    "nan-image-size-setup": Case("stereo", _set_setup_size([NAN, 960]), 2, NUM + "|image_size"),
    "nan-measured": Case("gantry", _measured(NAN), 2, NUM + "|base_rotation"),
    "inf-measured": Case("gantry", _measured(INF), 2, NUM + "|base_rotation"),
    "nan-axis": Case("gantry", _joint(0, axis=[NAN, 0, 1]), 2, NUM + "|axis"),
    "nan-offset": Case("gantry", _joint(0, offset=NAN), 2, NUM + "|offset"),
    "inf-sigma-deg": Case("gantry", _joint(0, sigma_deg=INF), 2, NUM + "|sigma_deg"),
    "nan-fixed-pose": Case("stereo", _setup_key(["frames", 0, "joint"], {
        "type": "fixed", "pose": {"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [NAN, 0, 0]}}),
        2, NUM + "|pose|t"),
    # huge and otherwise impossible numbers
    "huge-image-point": Case("stereo", _set_point(1e300), 2, "image|outside|image_points"),
    "huge-fx": Case("stereo", _set_initial("fx", 1e300), (1, 2), "fx"),
    "huge-measured": Case("gantry", _measured(1e300), (1, 2), "base_rotation"),
    "huge-image-size": Case("stereo", _set_obs_size([10 ** 20, 960]), 2, "image_size"),
    "zero-image-size": Case("stereo", _set_setup_size([0, 960]), 2, "image_size"),
    "negative-image-size": Case("stereo", _set_setup_size([-1280, 960]), 2, "image_size"),
    "fractional-image-size": Case("stereo", _set_setup_size([1280.5, 960]), 2, "image_size"),
    "short-image-size": Case("stereo", _set_setup_size([1280]), 2, "image_size"),
    "bool-image-size": Case("stereo", _set_setup_size([True, 960]), 2, "image_size"),
    "corners-outside-image": Case("stereo", e_corners_outside, 2, "outside|image"),
    "three-coordinates": Case("stereo", e_three_coords, 2, "image_points"),
    "string-coordinates": Case("stereo", e_string_coords, 2, "image_points"),
    "null-camera": Case("stereo", e_null_camera, 2, "camera1"),
    "scaled-rotation": Case("stereo", e_scaled_rotation, 2, "rotation|initial_pose|R"),
    "zero-axis": Case("gantry", _joint(0, axis=[0, 0, 0]), 2, "axis"),
    "axis-two-values": Case("gantry", _joint(0, axis=[0, 1]), 2, "axis"),
    "measured-missing": Case("gantry", e_measured_missing, 2, "base_rotation"),
    "measured-string": Case("gantry", _measured("ten"), 2, "base_rotation"),
    "measured-bool": Case("gantry", _measured(True), 2, "base_rotation"),
    "negative-sigma-deg": Case("gantry", _joint(0, sigma_deg=-1.0), 2, "sigma_deg"),
    "zero-sigma-deg": Case("gantry", _joint(0, sigma_deg=0.0), 2, "sigma_deg"),
}
CASE_IDS = list(CASES)


@pytest.fixture(scope="module")
def degenerate(tmp_path_factory, rigs):
    """case id -> (sandbox holding its inputs, runs so far): calibrate and check share them."""
    made: dict = {}

    def get(key):
        if key not in made:
            box = Sandbox(tmp_path_factory.mktemp("degenerate"))
            write_inputs(box, *CASES[key].inputs(rigs))
            made[key] = (box, {})
        return made[key]

    return get


def _variant(case: Case) -> list[str]:
    return ["--variant", case.variant] if case.variant else []


def _calibrate(box, case, capfd):
    return run_cli(["calibrate", box.setup, box.obs, "-o", box.out, *_variant(case)], box, capfd)


def _words(run, case: Case) -> None:
    if case.words and (run.code != 0 or run.argv[0] in case.always):
        assert re.search(case.words, run.err + run.out), (
            f"the message does not say what is wrong ({case.words!r}){run.describe()}")


@pytest.mark.parametrize("key", CASE_IDS)
def test_degenerate_calibrate(key, degenerate, capfd):
    case = CASES[key]
    box, runs = degenerate(key)
    run = runs["calibrate"] = _calibrate(box, case, capfd)
    assert_clean(run, case.codes, box)
    _words(run, case)
    if run.code != 0:
        assert not box.out.exists(), f"a refused calibrate left OUTDIR{run.describe()}"
    else:
        cal = json.loads((box.out / "calibration.json").read_text(encoding="utf-8"))
        assert all(math.isfinite(v) for c in cal["cameras"].values()
                   for v in c["intrinsics"].values())


@pytest.mark.parametrize("key", CASE_IDS)
def test_degenerate_check_agrees(key, degenerate, capfd):
    case = CASES[key]
    box, runs = degenerate(key)
    target = box.named / "check.json"
    box.allow(target)
    run = run_cli(["check", box.setup, box.obs, "--json", target, *_variant(case)], box, capfd)
    assert_clean(run, (0, 2), box)
    if 0 not in case.codes and not case.determined:
        assert run.code == 2, f"check passes what calibrate must refuse{run.describe()}"
    _words(run, case)
    doc = load_json(target) if target.exists() else None
    cal = runs.get("calibrate") or _calibrate(box, case, capfd)
    assert_agree(run, doc, cal)


# --------------------------------------------------------------------------- wrong but solvable
def _scale_targets(obs_list, factor):
    for ob in obs_list:
        ob["target_points"] = [[factor * x for x in p] for p in ob["target_points"]]


def w_square_one_camera(s, o):
    _scale_targets(_cam_obs(o, "camera2"), 1.25)
    return ["camera2"]


def w_square_some_configs(s, o):
    bad = o["configurations"][3:6]
    for cfg in bad:
        _scale_targets(cfg["observations"], 1.25)
    return [cfg["id"] for cfg in bad]


def w_flipped_stereo(s, o):
    """camera1's view in c04 and camera2's in c07 (flipping both views of one configuration
    is a board turned by 180 degrees: consistent data, the board is casual)."""
    out = []
    for i, cam in ((4, "camera1"), (7, "camera2")):
        cfg = o["configurations"][i]
        for ob in cfg["observations"]:
            if ob["camera"] == cam:
                ob["image_points"] = ob["image_points"][::-1]
        out.append(cfg["id"])
    return out


def w_flipped_gantry(s, o):
    bad = [o["configurations"][i] for i in (5, 11, 17)]
    for cfg in bad:
        for ob in cfg["observations"]:
            ob["image_points"] = ob["image_points"][::-1]
    return [cfg["id"] for cfg in bad]


WRONG = {
    "square-size-one-camera": ("stereo12", w_square_one_camera),
    "square-size-three-configs": ("stereo12", w_square_some_configs),
    "flipped-two-views-stereo": ("stereo12", w_flipped_stereo),
    "flipped-three-views-gantry": ("gantry", w_flipped_gantry),
}


@pytest.mark.parametrize("key", list(WRONG))
def test_wrong_data_is_named(key, sb, capfd, rigs):
    """Solvable but wrong: exit 0 without a warning is a silent wrong answer. A warning (or a
    refusal) must name the suspects (camera or configuration ids)."""
    rig, edit = WRONG[key]
    s, o = deep(rigs[rig][0]), deep(rigs[rig][1])
    suspects = edit(s, o)
    write_inputs(sb, s, o)
    run = run_cli(["calibrate", sb.setup, sb.obs, "-o", sb.out], sb, capfd)
    assert_clean(run, (0, 1, 2), sb)
    text = run.out + run.err
    if run.code == 0:
        cal = load_json(sb.out / "calibration.json")
        assert cal["warnings"], f"exit 0 and no warning on wrong data{run.describe()}"
        text += " ".join(cal["warnings"])
    missing = [x for x in suspects if x not in text]
    assert not missing, f"the suspects {missing} are not named{run.describe()}"


def test_one_gross_outlier_robust(sb, capfd, rigs):
    """One corner ~1170 px off with --loss huber:1.5 --reject: the good corners are kept, the
    outlier rejected, no talk of a collinear target."""
    s, o = deep(rigs["stereo12"][0]), deep(rigs["stereo12"][1])
    ob = o["configurations"][2]["observations"][0]
    ob["image_points"][10] = [ob["image_points"][10][0] + 1100.0, ob["image_points"][10][1] + 400.0]
    write_inputs(sb, s, o)
    run = run_cli(["calibrate", sb.setup, sb.obs, "-o", sb.out, "--loss", "huber:1.5",
                   "--reject"], sb, capfd)
    assert_clean(run, 0, sb)
    assert "collinear" not in run.out + run.err
    cal = load_json(sb.out / "calibration.json")
    assert cal["residuals"]["all"]["rms_px_per_coordinate"] < 0.5, run.describe()


@pytest.mark.parametrize("rig", ["stereo", "stereo12", "mono", "gantry"])
def test_clean_rig_has_no_warning(rig, sb, capfd, rigs):
    """The control: the rigs untouched give exit 0 and no warning (the cases above can fail
    for the right reason only)."""
    write_inputs(sb, rigs[rig][0], rigs[rig][1])
    run = run_cli(["calibrate", sb.setup, sb.obs, "-o", sb.out], sb, capfd)
    assert_clean(run, 0, sb)
    assert "WARNING" not in run.out + run.err, run.describe()
    assert load_json(sb.out / "calibration.json")["warnings"] == [], run.describe()


# --------------------------------------------------------------------------- calibration.json
def _cal_edit(path, value=None, delete=False):
    def edit(cal):
        d = cal
        for k in path[:-1]:
            d = d[k]
        if delete:
            del d[path[-1]]
        else:
            d[path[-1]] = value
    return edit


CAL_CASES = {
    "missing-fx": (_cal_edit(["cameras", "camera1", "intrinsics", "fx"], delete=True), "fx"),
    "null-camera": (_cal_edit(["cameras", "camera1"], None), "camera1"),
    "nan-fx": (_cal_edit(["cameras", "camera1", "intrinsics", "fx"], NAN), "fx|NaN"),
    "inf-k1": (_cal_edit(["cameras", "camera2", "intrinsics", "k1"], INF), "k1|Infinity"),
    "string-fx": (_cal_edit(["cameras", "camera1", "intrinsics", "fx"], "7000"), "fx"),
    "extra-intrinsic": (_cal_edit(["cameras", "camera1", "intrinsics", "k9"], 0.0), "k9"),
    "not-a-rotation": (_cal_edit(["frames", "camera2", "pose", "R"],
                                 [[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "camera2|R|rotation"),
    "nan-translation": (_cal_edit(["frames", "camera2", "pose", "t"], [NAN, 0, 0]), "camera2|t"),
    "bad-joint": (_cal_edit(["frames", "camera2", "joint"], "wobbly"), "wobbly|joint"),
    "no-cameras": (_cal_edit(["cameras"], delete=True), "cameras"),
    "cameras-list": (_cal_edit(["cameras"], []), "cameras"),
    "bad-format": (_cal_edit(["format"], "slrigid-calibration/7"), "format"),
    "image-size-string": (_cal_edit(["cameras", "camera1", "image_size"], "1280x960"),
                          "image_size"),
}
CAL_TEXT = {"empty": "", "not-json": "{not json", "array": "[1, 2, 3]", "null": "null"}


@pytest.mark.parametrize("fmt", ["opencv", "kalibr", "json"])
@pytest.mark.parametrize("key", list(CAL_CASES) + list(CAL_TEXT))
def test_malformed_calibration_export(key, fmt, sb, capfd, solved):
    sb.out.mkdir()
    if key in CAL_TEXT:
        text, words = CAL_TEXT[key], "calibration.json"
    else:
        edit, words = CAL_CASES[key]
        cal = load_json(solved("stereo").out / "calibration.json")
        edit(cal)
        text = json.dumps(cal)
    (sb.out / "calibration.json").write_text(text, encoding="utf-8")
    run = run_cli(["export", sb.out, "--format", fmt], sb, capfd)
    assert_clean(run, 2, sb)
    assert re.search(words, run.err), run.describe()
    assert "calibration.json" in run.err, run.describe()
    assert sorted(p.name for p in sb.out.iterdir()) == ["calibration.json"]


REPORT_BAD = {
    "options-string": (["inputs", "options"], "fast please", "options"),
    "options-unknown-key": (["inputs", "options", "warp"], 9, "options|warp"),
    "options-bad-loss": (["inputs", "options", "loss"], "squared:-1", "loss|options"),
    "options-bad-iterations": (["inputs", "options", "max_iterations"], -5,
                               "max_iterations|options"),
    "inputs-null": (["inputs"], None, "inputs"),
    "setup-missing": (["inputs", "setup"], "/nonexistent/setup.yaml", "setup"),
    "sha-mismatch": (["inputs", "observations_sha256"], "0" * 64, "sha256|observations"),
    "variant-unknown": (["inputs", "variant"], "nosuch", "nosuch|variant"),
}


@pytest.mark.parametrize("key", list(REPORT_BAD))
def test_malformed_calibration_report(key, sb, capfd, solved):
    from harness import copy_tree

    copy_tree(solved("mono").inputs, sb.inputs)
    copy_tree(solved("mono").out, sb.out)
    relocate(sb)
    cal = load_json(sb.out / "calibration.json")
    path, value, words = REPORT_BAD[key]
    d = cal
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value
    (sb.out / "calibration.json").write_text(json.dumps(cal), encoding="utf-8")
    run = run_cli(["report", sb.out], sb, capfd)
    assert_clean(run, 2, sb)
    assert re.search(words, run.err), run.describe()
    assert sorted(p.name for p in sb.out.iterdir()) == ["calibration.json"]


# --------------------------------------------------------------------------- detect
def _blank_png(w=640, h=480, value=255) -> bytes:
    import cv2

    ok, png = cv2.imencode(".png", np.full((h, w), value, np.uint8))
    assert ok
    return png.tobytes()


def _png_header(width: int, height: int) -> bytes:
    """A tiny PNG that claims width x height grey pixels (one short IDAT)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(b"\x00" * 1024)) + chunk(b"IEND", b""))


def _detect(sb, capfd, images, *extra, setup=None, measured=None):
    write_setup(sb.setup, setup or detect_setup())
    put_images(sb.inputs / "images", images)
    target = sb.named / "observations.json"
    sb.allow(target)
    argv = ["detect", sb.setup, sb.inputs / "images", "-o", target, "--quiet", *extra]
    return run_cli(argv, sb, capfd), target


def test_detect_no_board_anywhere(sb, capfd):
    run, target = _detect(sb, capfd, {f"c{i:02d}.png": _blank_png() for i in range(3)})
    assert_clean(run, 2, sb)
    assert not target.exists()
    # the subject of the message (the path it starts with) is the images, not the output file
    # (which may be mentioned after, as what is not written)
    subject = run.err.strip().removeprefix("slrigid: error: ")
    assert subject.startswith(str(sb.inputs / "images")), (
        f"the message is not about the images{run.describe()}")
    assert re.search(r"image|board", run.err), run.describe()


@pytest.mark.parametrize("kind", ["zero-bytes", "text", "truncated", "bad-crc"])
def test_detect_broken_image(kind, sb, capfd, board_images):
    images = dict(board_images)
    good = images["c00.png"]
    images["c03.png"] = {"zero-bytes": b"", "text": b"not an image\n",
                         "truncated": good[: len(good) // 3],
                         "bad-crc": good[:40] + bytes([good[40] ^ 0xFF]) + good[41:]}[kind]
    run, target = _detect(sb, capfd, images)
    assert_clean(run, (0, 2), sb)
    assert "c03" in run.out + run.err, f"the broken image is not named{run.describe()}"


def test_detect_huge_png_header(sb):
    """50000 x 50000 claimed in 200 bytes: refused from the header, not decoded (2.3 GiB)."""
    write_setup(sb.setup, detect_setup())
    put_images(sb.inputs / "images", {"c00.png": _png_header(50000, 50000)})
    target = sb.named / "observations.json"
    sb.allow(target)
    run = run_sub(["detect", sb.setup, sb.inputs / "images", "-o", target, "--quiet"], sb,
                  preexec=limits(address_space=2 * GiB), timeout=60)
    assert_clean(run, (0, 2), sb)
    assert "c00" in run.out + run.err, run.describe()
    assert run.seconds < 30, run.describe()


@pytest.mark.parametrize("board", ["chessboard:100000x100000:0.025", "chessboard:1x1:0.025",
                                   "chessboard:9x6:0", "chessboard:9x6:-1", "chessboard:9x6:nan",
                                   "chessboard:9x6:inf", "chessboard:axb:0.025",
                                   "charuco:8x6:0.03:0.04:DICT_4X4_50",
                                   "charuco:8x6:0.03:0.02:DICT_NOSUCH", "hexboard:3x3:1"])
def test_detect_bad_board(board, sb, board_images):
    """--board specs that make no board (or one of 10^10 corners): exit 2, quickly, under a
    2 GiB address-space limit (a process of its own)."""
    write_setup(sb.setup, detect_setup(board=None))
    put_images(sb.inputs / "images", board_images)
    target = sb.named / "observations.json"
    sb.allow(target)
    run = run_sub(["detect", sb.setup, sb.inputs / "images", "-o", target, "--quiet",
                   "--board", board], sb, preexec=limits(address_space=2 * GiB), timeout=60)
    assert_clean(run, 2, sb)
    assert "board" in run.err, run.describe()
    assert not target.exists()


MEASURED_BAD = {"nan": "c00: {board: .nan}\n", "string": "c00: {board: ten}\n",
                "not-mapping": "[1, 2, 3]\n", "unknown-config": "c99: {board: 1.0}\n"}


@pytest.mark.parametrize("key", list(MEASURED_BAD))
def test_detect_bad_measured(key, sb, capfd, board_images):
    """Bad --measured values are reported against the measured file, not the output."""
    measured = sb.inputs / "measured.yaml"
    measured.write_text(MEASURED_BAD[key])
    run, target = _detect(sb, capfd, board_images, "--measured", measured)
    assert_clean(run, (0, 2) if key == "unknown-config" else 2, sb)
    if run.code == 2:
        assert "measured.yaml" in run.err and "observations.json" not in run.err, run.describe()


def test_detect_symlinked_camera_folder(sb, capfd, board_images):
    """A camera folder that is a symbolic link: followed, or skipped with a word about it."""
    real = sb.inputs / "elsewhere"
    put_images(real, board_images)
    (sb.inputs / "images").mkdir()
    (sb.inputs / "images" / "camera").symlink_to(real / "camera", target_is_directory=True)
    write_setup(sb.setup, detect_setup())
    target = sb.named / "observations.json"
    sb.allow(target)
    run = run_cli(["detect", sb.setup, sb.inputs / "images", "-o", target, "--quiet"], sb, capfd)
    assert_clean(run, (0, 2), sb)
    if run.code == 0:
        n = sum(len(c["observations"]) for c in load_json(target)["configurations"])
        assert n == 3 or re.search("link", run.out + run.err), run.describe()
    else:
        assert re.search("link", run.err), f"skipped without saying so{run.describe()}"


def test_detect_images_of_wrong_size(sb, capfd, board_images):
    """Images of another size than the setup's image_size: refused naming the image."""
    import cv2

    img = cv2.imdecode(np.frombuffer(board_images["c01.png"], np.uint8), cv2.IMREAD_GRAYSCALE)
    ok, png = cv2.imencode(".png", cv2.resize(img, (320, 240)))
    images = dict(board_images, **{"c01.png": png.tobytes()})
    run, _ = _detect(sb, capfd, images)
    assert_clean(run, (0, 2), sb)
    if run.code == 2:
        assert "c01" in run.err
    else:
        assert "c01" in run.out + run.err, f"a wrong-size image used silently{run.describe()}"


# --------------------------------------------------------------------------- synth
@pytest.mark.parametrize("noise", ["1e300", "1e6", "nan", "inf", "-0.1"])
def test_synth_absurd_noise(noise, sb, capfd):
    """Either refused, or files slrigid's own reader accepts."""
    from slrigid.io.readers import load_observations, load_setup

    run = run_cli(["synth", "stereo_pair", "-o", sb.out, "--noise", noise], sb, capfd)
    assert_clean(run, (0, 2), sb)
    if noise in ("nan", "inf", "-0.1"):
        assert run.code == 2 and "noise" in run.err, run.describe()
    if run.code == 0:
        setup = load_setup(str(sb.out / "setup.yaml"))
        load_observations(str(sb.out / "observations.json"), setup)
    else:
        assert not sb.out.exists()


@pytest.mark.parametrize("seed", ["-1", "1e3", "99999999999999999999999", "x"])
def test_synth_odd_seed(seed, sb, capfd):
    run = run_cli(["synth", "stereo_pair", "-o", sb.out, "--seed", seed], sb, capfd)
    assert_clean(run, (0, 2), sb)
    if run.code == 2:
        assert "seed" in run.err, run.describe()


# --------------------------------------------------------------------------- YAML numbers
def test_yaml_numbers_in_setup_roundtrip(sb, capfd, rigs):
    """The control for the NaN cases: the rig written as YAML reads back and calibrates."""
    s, o = rigs["stereo"][0], rigs["stereo"][1]
    text = yaml.safe_dump(s, sort_keys=False)
    write_setup(sb.setup, text)
    write_obs(sb.obs, o)
    run = run_cli(["check", sb.setup, sb.obs], sb, capfd)
    assert_clean(run, 0, sb)

