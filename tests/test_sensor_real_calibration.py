"""Colour -> gradient calibration and Poisson depth, on the 24 real GelSight Mini presses."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tacpat.errors import TacpatError
from tacpat.sensor.calibration import (
    BallPresses,
    ball_gradients,
    calibrate,
    evaluate_on_presses,
    lighting_gain_offset,
    load_ball_presses,
    load_calibration,
    locate_ball_contact,
    save_calibration,
    summarise,
)
from tacpat.sensor.reconstruct import (
    depth_mm_from_gradients,
    fit_sphere,
    measure_ball_press,
    poisson_depth_px,
    poisson_depth_px_dirichlet,
)
from tacpat.sensor.taxim_data import calibration_dir

MM_PER_PX = 0.0295  # Taxim's GelSight Mini data: 640 x 480 at 0.0295 mm/px
BALL_RADIUS_MM = 2.0  # 4.00 mm ball (Taxim's calibration procedure; the data does not say)
TACPAT = Path(sys.executable).with_name("tacpat")


@pytest.fixture(scope="module")
def datapack() -> Path:
    return calibration_dir() / "dataPack.npz"


@pytest.fixture(scope="module")
def presses(datapack) -> BallPresses:
    return load_ball_presses(datapack)


@pytest.fixture(scope="module")
def cal_first_half(presses):
    return calibrate(presses.subset(range(12)), BALL_RADIUS_MM, MM_PER_PX)


def _sphere_cap(shape_hw, centre, ball_r_px, depth_px):
    v, u = np.mgrid[0 : shape_hw[0], 0 : shape_hw[1]].astype(float)
    d2 = (u - centre[0]) ** 2 + (v - centre[1]) ** 2
    return np.clip(np.sqrt(np.clip(ball_r_px**2 - d2, 0, None)) - (ball_r_px - depth_px), 0, None)


def test_poisson_integrates_a_sphere_cap_back():
    z = _sphere_cap((120, 160), (83.3, 55.7), 40.0, 10.0)
    gy, gx = np.gradient(z)
    zr = poisson_depth_px(gx, gy)
    assert abs(float(zr.mean())) < 1e-3  # gradients fix the height up to a constant: mean 0
    # relative to the untouched gel (the median pixel) the cap comes back
    assert np.abs((zr - np.median(zr)) - z).max() < 0.3  # px, with z up to 10 px
    depth = depth_mm_from_gradients(gx, gy, 0.05)
    assert np.abs(depth - z * 0.05).max() < 0.3 * 0.05 and depth.dtype == np.float32


def test_poisson_free_boundary_keeps_contact_across_the_border():
    # a face tilted across the whole view (no untouched border): a ramp. The free (Neumann)
    # boundary integrates it back; the old zero-border solver cannot (it pins the border to 0).
    v, u = np.mgrid[0:90, 0:120].astype(float)
    z = 0.1 * u + 0.05 * v
    gy, gx = np.gradient(z)
    zr = poisson_depth_px(gx, gy)
    assert np.abs((zr - zr.mean()) - (z - z.mean())).max() < 1e-3
    zd = poisson_depth_px_dirichlet(gx, gy)
    assert np.abs((zd - zd.mean()) - (z - z.mean())).max() > 1.0


def test_measure_ball_press_on_an_exact_cap():
    mm = 0.05
    depth = _sphere_cap((200, 240), (121.4, 97.2), 2.0 / mm, 0.6 / mm) * mm
    fit = measure_ball_press(depth, mm)
    contact_px = np.sqrt(2 * 2.0 * 0.6 - 0.6**2) / mm
    assert np.hypot(*(fit.centre_px - (121.4, 97.2))) < 0.1
    assert abs(fit.sphere_radius_mm - 2.0) < 0.01
    assert abs(fit.contact_radius_px - contact_px) < 2.5  # px: the slope peak is ~2 px wide


def test_fit_sphere_refuses_too_few_points():
    with pytest.raises(TacpatError, match="at least 4 points"):
        fit_sphere(np.zeros((3, 3)))


@pytest.mark.parametrize("train,test", [(range(12), range(12, 24)), (range(12, 24), range(12))])
def test_held_out_real_presses(presses, train, test):
    """Calibrate on one half of the real presses, reconstruct the other half from colour alone."""
    report = calibrate(presses.subset(list(train)), BALL_RADIUS_MM, MM_PER_PX)
    assert len(report.used) == 12 and not report.skipped
    results = evaluate_on_presses(report.calibration, presses.subset(list(test)))
    s = summarise(results, BALL_RADIUS_MM)
    centre_err = np.array([r.centre_error_px for r in results])
    # The hand labels themselves scatter by several px (see docs/sensor_real.md): bounds are
    # those a user would accept for finding a 4 mm ball at 0.03 mm/px.
    assert s["centre_error_px_median"] < 10.0
    assert (centre_err < 6.0).sum() >= 3
    assert s["radius_error_px_mean_abs"] < 20.0
    assert abs(s["sphere_radius_mm_mean"] - BALL_RADIUS_MM) < 0.3
    for r in results:
        assert 0.4 < r.max_depth_mm < 2.0  # pressed, not flat, not through the gel
        assert 1.3 < r.sphere_radius_mm < 2.8


def test_calibration_without_labels_locates_contacts(presses):
    """A folder of photos has no labels: contacts are found from colour and still calibrate."""
    unlabelled = BallPresses(presses.rgb[:12], presses.background_rgb)
    cal = calibrate(unlabelled, BALL_RADIUS_MM, MM_PER_PX).calibration
    s = summarise(evaluate_on_presses(cal, presses.subset(range(12, 24))), BALL_RADIUS_MM)
    assert s["centre_error_px_median"] < 10.0
    assert 1.5 < s["sphere_radius_mm_mean"] < 2.6


def test_locate_contact_agrees_with_labels(presses):
    errs = [
        np.hypot(
            *(locate_ball_contact(presses.rgb[i], presses.background_rgb)[0] - presses.centre_px[i])
        )
        for i in range(24)
    ]
    assert np.median(errs) < 10.0


def test_no_contact_gives_no_depth_and_locating_fails(presses, cal_first_half):
    rng = np.random.default_rng(0)
    bg = presses.background_rgb
    noisy = np.clip(bg + rng.normal(0, 2.0, bg.shape), 0, 255).astype(np.uint8)
    depth = cal_first_half.calibration.depth_mm(noisy, bg)
    assert depth.max() < 0.05  # mm: noise does not integrate into a dent
    with pytest.raises(TacpatError, match="no contact"):
        locate_ball_contact(noisy, bg)


def test_calibration_file_roundtrip_and_refusals(tmp_path, presses, cal_first_half):
    cal = cal_first_half.calibration
    path = save_calibration(cal, tmp_path / "cal.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["cal.npz"]  # no temp file left behind
    back = load_calibration(path)
    d1 = cal.depth_mm(presses.rgb[20], presses.background_rgb)
    assert np.array_equal(d1, back.depth_mm(presses.rgb[20], presses.background_rgb))
    np.savez(tmp_path / "other.npz", a=1)
    with pytest.raises(TacpatError, match="not a tacpat colour calibration"):
        load_calibration(tmp_path / "other.npz")
    with pytest.raises(TacpatError, match="no such calibration file"):
        load_calibration(tmp_path / "missing.npz")
    with pytest.raises(TacpatError, match="calibration was made at 640x480"):
        cal.depth_mm(presses.rgb[0][:240, :320], presses.background_rgb[:240, :320])


def test_press_that_does_not_touch_is_skipped_not_fatal(presses):
    imgs = np.stack([presses.rgb[0], presses.background_rgb, presses.rgb[1]])
    report = calibrate(BallPresses(imgs, presses.background_rgb), BALL_RADIUS_MM, MM_PER_PX)
    assert report.used == ("press 0", "press 2")
    assert report.skipped[0][0] == "press 1" and "no contact" in report.skipped[0][1]


def _write_folder(folder: Path, presses: BallPresses, indices, background=True):
    folder.mkdir()
    if background:
        cv2.imwrite(str(folder / "background.png"), presses.background_rgb[..., ::-1])
    for i in indices:
        cv2.imwrite(str(folder / f"press_{i:02d}.png"), presses.rgb[i][..., ::-1])


def test_cli_calibrate_folder_and_evaluate(tmp_path, presses, datapack):
    _write_folder(tmp_path / "presses", presses, range(6))
    out = tmp_path / "cal.npz"
    res = subprocess.run(
        [
            str(TACPAT),
            "sensor",
            "calibrate",
            str(tmp_path / "presses"),
            "--ball-radius-mm",
            "2.0",
            "--mm-per-px",
            "0.0295",
            "--out",
            str(out),
            "--json",
        ],
        check=False,
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["presses_used"] == 6 and summary["labels"] == "located from colour"
    res = subprocess.run(
        [str(TACPAT), "sensor", "evaluate", str(out), str(datapack), "--select", "12:24", "--json"],
        check=False,
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    ev = json.loads(res.stdout)
    assert ev["n"] == 12 and ev["centre_error_px_median"] < 12.0


def _calibrate_cli(folder, out, *extra):
    return subprocess.run(
        [str(TACPAT), "sensor", "calibrate", str(folder), "--ball-radius-mm", "2", *extra,
         "--out", str(out)],
        check=False, capture_output=True, text=True)


def test_cli_calibrate_bad_inputs(tmp_path, presses):
    out = tmp_path / "c.npz"
    _write_folder(tmp_path / "nobg", presses, range(2), background=False)
    res = _calibrate_cli(tmp_path / "nobg", out, "--mm-per-px", "0.0295")
    assert res.returncode == 2 and "no background image" in res.stderr
    # Images not at the configured 320x240 and no --mm-per-px: refused, nothing written.
    _write_folder(tmp_path / "big", presses, range(2))
    (tmp_path / "big" / "broken.png").write_bytes(b"not a png")
    res = _calibrate_cli(tmp_path / "big", out)
    assert res.returncode == 2 and "broken.png: not a readable image" in res.stderr
    (tmp_path / "big" / "broken.png").unlink()
    res = _calibrate_cli(tmp_path / "big", out)
    assert res.returncode == 2 and "pass --mm-per-px" in res.stderr
    res = _calibrate_cli(tmp_path / "big", out, "--mm-per-px", "0.0295", "--radius-reduction-mm", "-1")
    assert res.returncode == 2 and "radius reduction (-1.0 mm) must be >= 0" in res.stderr
    assert not out.exists()


# --- lighting drift against a stale background (issue 8) ------------------------------------


def _relit(rgb, gain, offset):
    return np.clip(np.rint(rgb.astype(float) * gain + offset), 0, 255).astype(np.uint8)


def test_lighting_fit_recovers_a_gain_and_offset_on_a_real_press(presses):
    # A real press (taxim's Mini, contact ~1.5 mm across) whose LEDs drifted per channel since the
    # background was taken, and a black-level shift: the fit sees the untouched gel only.
    rgb, bg = presses.rgb[20], presses.background_rgb
    gain_true, offset_true = np.array([1.12, 1.07, 0.93]), np.array([-3.0, 2.0, 4.0])
    gain, offset = lighting_gain_offset(_relit(rgb, gain_true, offset_true), bg)
    assert np.allclose(gain, gain_true, atol=0.01) and np.allclose(offset, offset_true, atol=1.0)
    # no drift: the fit leaves the frame alone (within a few hundredths of a level at the background)
    gain0, offset0 = lighting_gain_offset(rgb, bg)
    assert np.allclose(gain0, 1.0, atol=0.01) and np.abs(gain0 * bg.mean() + offset0 - bg.mean()).max() < 0.3


def test_drifted_real_press_reconstructs_like_the_undrifted_one(presses, cal_first_half):
    cal = cal_first_half.calibration
    rgb, bg = presses.rgb[20], presses.background_rgb
    drifted = _relit(rgb, np.array([1.10, 1.10, 1.10]), 0.0)  # LEDs 10 % brighter
    ref = cal.depth_mm(rgb, bg)
    depth = cal.depth_mm(drifted, bg)
    assert np.abs(depth - ref).mean() < 0.005 and np.percentile(np.abs(depth - ref), 99.9) < 0.05
    fit, fit_ref = measure_ball_press(depth, MM_PER_PX), measure_ball_press(ref, MM_PER_PX)
    assert np.hypot(*(fit.centre_px - fit_ref.centre_px)) < 1.0
    assert fit.max_depth_mm == pytest.approx(fit_ref.max_depth_mm, abs=0.02)
    # what the same frame gives without the correction: a phantom relief of millimetres
    from tacpat.sensor.calibration import colour_difference

    raw = colour_difference(drifted, bg, cal.blur_sigma_px, correct_lighting=False)
    assert np.median(np.linalg.norm(raw, axis=2)) > 8  # every pixel "changed colour"


def test_drifted_background_alone_is_still_no_contact(presses, cal_first_half):
    from tacpat.sensor.gelsight_mini import unusable_reason

    rng = np.random.default_rng(1)
    bg = presses.background_rgb
    noisy = np.clip(bg * 1.15 + 3.0 + rng.normal(0, 2.0, bg.shape), 0, 255).astype(np.uint8)
    assert unusable_reason(noisy, bg).startswith("no contact")
    assert cal_first_half.calibration.depth_mm(noisy, bg).max() < 0.05


def _unevenly_lit_presses(centres_px, shape_hw=(120, 200), ball_r_px=60.0, contact_r_px=14.0):
    """Ball presses on a gel lit unevenly (brightness 0.5 at the left to 1.0 at the right), whose
    colour change is the slope times the local light, as a LED-lit gel's is."""
    h, w = shape_hw
    light = np.linspace(0.5, 1.0, w)[None, :, None]
    background = np.clip(np.array([150.0, 140.0, 160.0]) * light * np.ones((h, 1, 1)), 0, 255)
    shading = np.array([[60.0, -20.0], [-30.0, 50.0], [20.0, 40.0]])   # (gx, gy) -> RGB change
    rgb = []
    for c in centres_px:
        gx, gy, _ = ball_gradients((h, w), c, contact_r_px, ball_r_px)
        change = np.stack([gx, gy], axis=-1) @ shading.T
        rgb.append(np.clip(np.rint(background + light * change), 0, 255).astype(np.uint8))
    centres = np.asarray(centres_px, float)
    return BallPresses(np.stack(rgb), np.rint(background).astype(np.uint8), centres,
                       np.full(len(centres), contact_r_px))


def test_a_press_on_the_dim_side_of_the_gel_reads_like_one_on_the_bright_side():
    # Calibrated with presses on the bright right half only, a ball pressed on the dim left reads
    # the ball's radius only when the colour change is flat-fielded by the background.
    train = _unevenly_lit_presses([(150.0, 40.0), (165.0, 80.0), (140.0, 65.0), (175.0, 50.0)])
    dim = _unevenly_lit_presses([(40.0, 60.0)])
    radius_mm = {}
    for flat_field in (True, False):
        cal = calibrate(train, 60.0 * 0.05, 0.05, bin_size=2.0, flat_field=flat_field).calibration
        radius_mm[flat_field] = evaluate_on_presses(cal, dim)[0].sphere_radius_mm
    assert radius_mm[True] == pytest.approx(3.0, rel=0.15)
    assert abs(radius_mm[False] - 3.0) > 2 * abs(radius_mm[True] - 3.0)


def _presses_lit_from_a_turning_direction(centres_px, shape_hw=(120, 220), ball_r_px=60.0,
                                          contact_r_px=14.0):
    """Ball presses on a gel whose light comes from a direction that turns by 120 degrees from the
    left edge to the right (LEDs at the sides seen from different places), evenly bright."""
    h, w = shape_hw
    background = np.full((h, w, 3), [150.0, 140.0, 160.0])
    turn = np.radians(np.linspace(-60.0, 60.0, w))[None, :]
    rgb = []
    for c in centres_px:
        gx, gy, _ = ball_gradients((h, w), c, contact_r_px, ball_r_px)
        along = gx * np.cos(turn) + gy * np.sin(turn)     # slope towards the light
        across = -gx * np.sin(turn) + gy * np.cos(turn)
        change = np.stack([60.0 * along, 50.0 * across, 20.0 * along + 40.0 * across], axis=-1)
        rgb.append(np.clip(np.rint(background + change), 0, 255).astype(np.uint8))
    centres = np.asarray(centres_px, float)
    return BallPresses(np.stack(rgb), np.rint(background).astype(np.uint8), centres,
                       np.full(len(centres), contact_r_px))


def test_a_gel_whose_light_turns_across_it_reads_a_ball_everywhere_with_anchored_tables():
    # Presses spread over the gel; a ball pressed between them (at a quarter of the width, where the
    # light comes from 30 degrees off the centre's direction) reads the ball's radius only with
    # the position-dependent tables: one table for every position mixes up the slope's direction.
    # This gel follows the ball to the contact's edge, so the whole labelled circle is trusted.
    train = _presses_lit_from_a_turning_direction(
        [(u, v) for u in (20.0, 70.0, 120.0, 170.0, 205.0) for v in (30.0, 90.0)])
    probe = _presses_lit_from_a_turning_direction([(50.0, 60.0), (150.0, 55.0)])
    radius_mm = {}
    for anchors in ((3, 5), None):
        cal = calibrate(train, 60.0 * 0.05, 0.05, bin_size=2.0, anchors=anchors,
                        radius_reduction_mm=0.0).calibration
        radius_mm[anchors] = [r.sphere_radius_mm for r in evaluate_on_presses(cal, probe)]
    assert radius_mm[(3, 5)] == pytest.approx([3.0, 3.0], rel=0.15)
    worst = {k: max(abs(r - 3.0) for r in radii) for k, radii in radius_mm.items()}
    assert worst[None] > 2 * worst[(3, 5)]


def test_anchored_tables_survive_the_file_and_a_damaged_one_is_refused(tmp_path, cal_first_half):
    cal = cal_first_half.calibration
    assert cal.anchor_tables is not None and cal.anchor_tables.shape[:2] == (7, 9)
    path = save_calibration(cal, tmp_path / "cal.npz")
    back = load_calibration(path)
    assert np.array_equal(back.anchor_tables, cal.anchor_tables)
    with np.load(path) as d:
        data = {k: d[k] for k in d.files}
    data["anchor_tables"] = data["anchor_tables"][:1]
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(TacpatError, match="anchor_tables"):
        load_calibration(tmp_path / "bad.npz")


def test_a_calibration_file_without_flat_field_loads_as_before(tmp_path, cal_first_half):
    cal = cal_first_half.calibration
    path = save_calibration(cal, tmp_path / "cal.npz")
    with np.load(path) as d:
        old = {k: d[k] for k in d.files if k not in ("flat_field", "anchor_tables")}
    np.savez(tmp_path / "old.npz", **old)
    before = load_calibration(tmp_path / "old.npz")
    assert cal.flat_field and not before.flat_field and before.anchor_tables is None
    assert load_calibration(path).flat_field



def test_a_frames_colour_change_asked_twice_is_the_same_and_editing_one_does_not_change_the_other(presses):
    from tacpat.sensor.calibration import colour_difference

    rgb, bg = presses.rgb[3], presses.background_rgb
    first = colour_difference(rgb, bg, 1.0, flat_field=True)
    expected = first.copy()
    plain = colour_difference(rgb, bg, 1.0)            # the kept change, not flat-fielded
    first -= 100.0                                      # a caller edits its copy
    again = colour_difference(rgb, bg, 1.0, flat_field=True)
    assert np.array_equal(again, expected) and not np.array_equal(plain, again)
    other = colour_difference(presses.rgb[4], bg, 1.0, flat_field=True)   # another frame: recomputed
    assert not np.array_equal(other, again)


def _presses_whose_gel_leaves_the_ball_before_the_edge(centres_px, shape_hw=(120, 160),
                                                        ball_r_px=40.0, contact_r_px=20.0):
    """Ball presses whose gel follows the ball to 0.75 of the contact radius, then flattens: at the
    labelled edge its slope is 0.4 of the ball's. The colour is the gel's slope, one table for
    every position."""
    h, w = shape_hw
    background = np.full((h, w, 3), [150.0, 140.0, 160.0])
    v, u = np.mgrid[0:h, 0:w]
    rgb = []
    for c in centres_px:
        gx, gy, _ = ball_gradients((h, w), c, contact_r_px, ball_r_px)
        frac = np.hypot(u - c[0], v - c[1]) / contact_r_px
        follows = np.clip(1.0 - 2.4 * (frac - 0.75), 0.4, 1.0)   # 1 inside 0.75, 0.4 at the edge
        gx, gy = gx * follows, gy * follows
        change = np.stack([80.0 * gx, 80.0 * gy, 40.0 * (gx + gy)], axis=-1)
        rgb.append(np.clip(np.rint(background + change), 0, 255).astype(np.uint8))
    return BallPresses(np.stack(rgb), np.rint(background).astype(np.uint8),
                       np.asarray(centres_px, float), np.full(len(centres_px), contact_r_px))


def test_the_labels_near_the_contact_edge_are_not_trusted_where_the_gel_leaves_the_ball():
    # Taught with the ball's slope up to the labelled edge, the table learns that the gentle
    # colours of the flattened rim mean steep slopes, and reads the gentle middle of the next
    # press too steep. With GelSight's radius reduction (the default) it reads the ball there.
    from tacpat.sensor.validate_sim import slope_ratios

    train = _presses_whose_gel_leaves_the_ball_before_the_edge(
        [(u, v) for u in (35.0, 80.0, 125.0) for v in (35.0, 85.0)])
    probe = _presses_whose_gel_leaves_the_ball_before_the_edge([(60.0, 60.0), (100.0, 60.0)])
    mm_per_px = 0.0634
    ratios = {}
    for reduction_mm in (0.0, 0.25):
        cal = calibrate(train, 40.0 * mm_per_px, mm_per_px, anchors=None,
                        radius_reduction_mm=reduction_mm).calibration
        ratios[reduction_mm] = slope_ratios(cal, probe, 40.0 * mm_per_px)
    inner, middle, _ = ratios[0.25]
    assert inner == pytest.approx(1.0, abs=0.15) and middle == pytest.approx(1.0, abs=0.15)
    assert ratios[0.0][0] > 1.5                   # the whole circle trusted: the middle reads steep
    with pytest.raises(TacpatError, match="radius reduction"):
        calibrate(train, 40.0 * mm_per_px, mm_per_px, radius_reduction_mm=-0.1)
