"""Realism of the simulator against the real GelSight Mini ball presses, the shared taxim loader, CLI."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tacpat.cli import app
from tacpat.frame import load_frame
from tacpat.sensor.sim import SimParams
from tacpat.sensor.taxim_data import (
    BALL_DIAMETER_MM,
    load_background_rgb,
    load_ball_presses,
    load_gelsight_mini_calibration,
    measure_noise_std_rgb,
)
from tacpat.sensor.validate_sim import ball_surface_z_mm, render_ball_press, score, validate

runner = CliRunner()


def test_taxim_calibration_loads_in_rgb_at_640x480():
    cal = load_gelsight_mini_calibration()
    assert cal.poly_rgb.shape == (3, 125, 125, 6) and cal.n_bins == 125
    assert (cal.width_px, cal.height_px, cal.mm_per_px) == (640, 480, 0.0295)
    assert cal.background_rgb.shape == (480, 640, 3) and cal.background_rgb.dtype == np.uint8
    assert len(cal.elastic_sigmas_mm) == 6 and cal.elastic_sigmas_mm[0] > cal.elastic_sigmas_mm[-1]
    presses = load_ball_presses()
    assert len(presses) == 24
    rgb, centre, radius = presses[0]
    assert rgb.shape == (480, 640, 3) and centre.shape == (2,) and 20 < radius < 80
    # the dataPack stores BGR; we hand out RGB: the Mini's corners are teal (little red)
    corner = load_background_rgb()[:60, :60].reshape(-1, 3).mean(axis=0)
    assert corner[0] < 0.5 * corner[1] and corner[0] < 0.5 * corner[2]
    noise = measure_noise_std_rgb()
    assert all(0.2 < s < 3.0 for s in noise)


def test_ball_surface_has_the_labelled_contact_radius():
    p = SimParams.calibration_grid()
    z, press = ball_surface_z_mm(np.array([320.0, 240.0]), 40.0, p)
    r = BALL_DIAMETER_MM / 2
    a = 40 * 0.0295
    assert press == pytest.approx(r - np.sqrt(r * r - a * a))
    m = (z.shape[0] - 480) // 2
    contact = z[m:-m, m:-m] < 0
    assert np.sqrt(contact.sum() / np.pi) == pytest.approx(40.0, abs=1.0)


def test_simulator_beats_the_unshaded_background_on_real_presses():
    presses = load_ball_presses()[::4]  # 6 of the 24, for time; `tacpat sim validate` runs all
    result = validate("flat", presses=presses)
    sim, bg = result["sim"], result["background"]
    # in the contact region, per channel, the rendered press is closer to reality than no press
    assert all(s < 0.8 * b for s, b in zip(sim["mae_contact_rgb"], bg["mae_contact_rgb"]))
    assert sim["ssim_contact"] > bg["ssim_contact"]
    # and it adds nothing wrong elsewhere: whole-frame error no worse than the background's
    assert all(s <= b + 0.05 for s, b in zip(sim["mae_rgb"], bg["mae_rgb"]))


def test_realism_holds_at_the_lines_resolution():
    # 320 x 240 over the calibration's field of view: real images area-averaged, the simulator
    # rendering directly on the coarse grid
    result = validate("flat", presses=load_ball_presses()[1::6], downsample=2)
    assert result["shape_hw"] == [240, 320] and result["mm_per_px"] == pytest.approx(0.059)
    sim, bg = result["sim"], result["background"]
    assert all(s < 0.8 * b for s, b in zip(sim["mae_contact_rgb"], bg["mae_contact_rgb"]))
    assert sim["ssim_contact"] > bg["ssim_contact"]


def test_swapped_colour_channels_would_be_caught():
    # taxim's note: the table's R and B are swapped. Rendering with R and B exchanged must score
    # worse than the background in R and B: the validation can tell a wrong optic from a right one
    press = load_ball_presses()[5]
    p = SimParams.calibration_grid()
    good = score(render_ball_press(press, p), press)
    bad = score(render_ball_press(press, p)[..., ::-1].copy(), press)
    assert bad.mae_contact_rgb[0] > 1.5 * good.mae_contact_rgb[0]
    assert bad.mae_contact_rgb[2] > 1.5 * good.mae_contact_rgb[2]


def test_cli_renders_a_library_pattern_to_a_frame_file(tmp_path):
    out = tmp_path / "f.npz"
    res = runner.invoke(app, ["sim", "frame", "--pattern-id", "1000003", "--x-mm", "1.5", "--theta-deg", "30",
                              "--seed", "2", "--out", str(out), "--png", str(tmp_path / "f.png"), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["pattern_id"] == 1000003 and summary["usable"]
    f = load_frame(out)
    assert f.truth.pattern_id == 1000003 and f.truth.x_mm == 1.5 and f.truth.theta_deg == 30.0
    assert f.rgb.shape == (240, 320, 3) and (tmp_path / "f.png").stat().st_size > 1000
    res = runner.invoke(app, ["sim", "frame", "--pattern-id", "1000003", "--resolution", "640x480",
                              "--out", str(tmp_path / "g.npz")])
    assert res.exit_code == 0, res.output
    g = load_frame(tmp_path / "g.npz")
    assert g.rgb.shape == (480, 640, 3) and g.mm_per_px == 0.0295


def test_cli_bad_input_is_a_clear_error_and_writes_nothing(tmp_path):
    out = tmp_path / "f.npz"
    res = runner.invoke(app, ["sim", "frame", "--pattern-id", "99999999", "--out", str(out)])
    assert res.exit_code != 0 and "not in library" in str(res.exception)
    res = runner.invoke(app, ["sim", "frame", "--pattern-id", "1000003", "--out", str(tmp_path / "f.txt")])
    assert res.exit_code != 0 and ".npz" in str(res.exception)
    res = runner.invoke(app, ["sim", "frame", "--pattern-id", "1000003", "--resolution", "1x1", "--out", str(out)])
    assert res.exit_code != 0 and "--resolution" in str(res.exception)
    assert list(tmp_path.iterdir()) == []


def test_cli_validate_produces_the_realism_and_reconstruction_figures():
    res = runner.invoke(app, ["sim", "validate", "--downsample", "4", "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["n_presses"] == 24 and r["sensor_model"] == "mini"
    assert len(r["sim"]["mae_contact_rgb"]) == 3 and len(r["background"]["mae_contact_rgb"]) == 3
    rec = r["reconstruction"]
    assert rec["simulated_presses"]["n"] == 24 and rec["real_presses"]["n"] == 24
    for row in (rec["simulated_presses"], rec["real_presses"]):
        assert 0 < row["cap_depth_mae_mm"] < 0.5 and 0.5 < row["sphere_radius_mm_mean"] < 4
    # the same calibration method reads a ball press of either kind as the ball away from the
    # contact's edge (labels trusted to the edge taught the simulated sensor's table 1.8x there)
    slopes = r["slopes"]
    for kind in ("simulated_presses", "real_presses"):
        inner, middle, _ = slopes[kind]
        assert 0.85 < inner < 1.25 and 0.85 < middle < 1.15, (kind, slopes[kind])
    res = runner.invoke(app, ["sim", "validate", "--sensor-model", "nope"])
    assert res.exit_code != 0 and "--sensor-model" in res.output + str(res.exception)


def test_cli_frame_modes_and_the_second_sensor(tmp_path):
    out = tmp_path / "e.npz"
    res = runner.invoke(app, ["sim", "frame", "--pattern-id", "1000003", "--depth-mode", "exact",
                              "--sensor-model", "gelsight", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    f = load_frame(out)
    assert f.depth_kind == "exact" and f.sensor_id == "sim:gelsight"
    assert np.array_equal(f.depth_mm, f.true_depth_mm)
    res = runner.invoke(app, ["sim", "frame", "--pattern-id", "1000003", "--out", str(out), "--json"])
    g = load_frame(out)
    assert res.exit_code == 0 and g.depth_kind == "reconstructed" and (g.depth_mm < 0).any()


@pytest.mark.parametrize("sensor_model", ["mini", "gelsight"])
def test_measured_noise_model_has_the_real_noise_where_perception_smooths(sensor_model):
    # Real frame-to-frame noise is spatially correlated: after the 1 px blur perception applies, and
    # at the scales the reconstruction integrates over, it is well above i.i.d. noise of the same
    # per-pixel std (the "white" model). The measured model must give what the real frames give.
    from tacpat.sensor.validate_sim import noise_realism

    r = noise_realism(sensor_model)
    real, white, measured = (np.asarray(r[k]) for k in ("real", "white", "measured"))
    for i in range(1, len(r["blurs_px"])):  # blurs of 1, 2, 4 px
        assert np.all(np.abs(measured[i] / real[i] - 1) < 0.12), (r["blurs_px"][i], measured[i], real[i])
        if r["blurs_px"][i] >= 2:  # measured: white / real 0.60-0.63 (Mini), 0.23-0.53 (gelsight)
            assert np.all(white[i] < 0.8 * real[i]), (r["blurs_px"][i], white[i], real[i])


def test_noise_model_is_checked():
    from tacpat.config import SensorConfig
    from tacpat.errors import TacpatError

    with pytest.raises(TacpatError, match="noise_model"):
        SimParams(noise_model="pink")
    # a per-pixel std is the white model's: with the measured one it would be silently ignored
    sensor = SensorConfig(sim={"noise_std_rgb": [1.0, 1.0, 1.0]})
    with pytest.raises(TacpatError, match="noise_model: white"):
        SimParams.from_config(sensor)
    white = SimParams.from_config(SensorConfig(sim={"noise_std_rgb": [1.0, 1.0, 1.0], "noise_model": "white"}))
    assert white.noise_std_rgb == (1.0, 1.0, 1.0) and white.noise_model == "white"
