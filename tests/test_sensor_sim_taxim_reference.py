"""Taxim's own renderer (numpy transcription) against our simulator, and the remeasured labels."""

import numpy as np
from typer.testing import CliRunner

from tacpat.cli import app
from tacpat.sensor import taxim_reference
from tacpat.sensor.sim import SimParams
from tacpat.sensor.taxim_data import BALL_DIAMETER_MM, BallPress, load_ball_presses
from tacpat.sensor.validate_sim import remeasure_labels, render_ball_press, score

runner = CliRunner()


def _taxim_image(press, **kwargs):
    hm, press_mm = taxim_reference.ball_height_map_mm(press.centre_px, press.radius_px, BALL_DIAMETER_MM)
    return taxim_reference.render(hm, press_mm, **kwargs)


def test_our_simulator_is_taxims_pipeline_without_its_zero_bin_and_shadow():
    # same press, Taxim's own steps (zero-tilt bin subtracted, no shadow) vs our renderer
    press = load_ball_presses()[5]
    ours = render_ball_press(press, SimParams.calibration_grid()).astype(float)
    taxim = _taxim_image(press, with_shadow=False, lookup_zero_bin=False).astype(float)
    diff = np.abs(ours - taxim)
    assert diff.mean() < 0.5 and np.percentile(diff, 99) < 4.0


def test_taxims_zero_tilt_bin_tints_the_untouched_gel():
    # Taxim applies its table's zero-tilt colour everywhere: far from the press the image is off
    # the real frame by >10 levels in B, while the flat reference stays within noise
    press = load_ball_presses()[0]
    far = np.zeros(press.rgb.shape[:2], bool)
    far[:80, :] = True
    full = _taxim_image(press, with_shadow=True).astype(float)
    flat = _taxim_image(press, with_shadow=True, lookup_zero_bin=False).astype(float)
    real = press.rgb.astype(float)
    assert np.abs(full - real)[far].mean(axis=0)[2] > 10
    assert np.abs(flat - real)[far].mean(axis=0).max() < 4
    # the shadow pass darkens near the contact and nowhere else
    no_shadow = _taxim_image(press, with_shadow=False, lookup_zero_bin=False).astype(float)
    assert np.abs(flat - no_shadow)[far].mean() < 1.0


def test_remeasured_labels_recover_known_circles_of_simulated_presses():
    params = SimParams.calibration_grid()
    blank = np.zeros((480, 640, 3), np.uint8)   # render_ball_press reads only the circle
    truth = [(np.array([300.0, 250.0]), 35.0), (np.array([350.0, 210.0]), 50.0)]
    sims = [BallPress(render_ball_press(BallPress(blank, c, a), params), c, -1.0) for c, a in truth]
    got = remeasure_labels(sims, params)
    for (c, a), g in zip(truth, got):
        # the centroid's bias varies a little with size and place (the lookup depends on the
        # position); 2.5 px against hand-drawn labels off by up to 22 px
        assert np.linalg.norm(g.centre_px - c) < 2.5
        assert abs(g.radius_px - a) < 3.0


def test_remeasured_labels_score_better_than_the_hand_drawn_ones():
    params = SimParams.calibration_grid()
    presses = load_ball_presses()[13:16]   # 13 and 15: labels far from where the press shows
    fixed = remeasure_labels(presses, params)
    mae_label = np.mean([score(render_ball_press(p, params), p).mae_rgb for p in presses], axis=0)
    mae_fixed = np.mean([score(render_ball_press(f, params), p).mae_rgb for p, f in zip(presses, fixed)],
                        axis=0)
    assert np.all(mae_fixed < mae_label)   # whole frame: the same pixels in both


def test_cli_validate_prints_the_target_and_takes_remeasured_labels():
    res = runner.invoke(app, ["sim", "validate", "--downsample", "4", "--labels", "remeasured",
                              "--no-reconstruction"])
    assert res.exit_code == 0, res.output
    assert "labels 'remeasured'" in res.output and "target: contact MAE <= 5" in res.output
    res = runner.invoke(app, ["sim", "validate", "--labels", "nope"])
    assert res.exit_code != 0 and "--labels" in res.output + str(res.exception)
    res = runner.invoke(app, ["sim", "validate", "--downsample", "2", "--taxim-reference"])
    assert res.exit_code != 0 and "--taxim-reference" in res.output + str(res.exception)
