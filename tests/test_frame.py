import numpy as np
import pytest

from tacpat.coordinates import mm_from_px, px_from_mm
from tacpat.errors import TacpatError
from tacpat.frame import GroundTruth, TactileFrame, load_frame, save_frame
from tacpat.pattern import rasterize_mask


def _frame(h=240, w=320):
    rgb = np.zeros((h, w, 3), np.uint8)
    depth = np.zeros((h, w), np.float32)
    depth[100:140, 150:170] = 0.2
    return TactileFrame(rgb=rgb, depth_mm=depth, mm_per_px=0.0634, timestamp_s=1.5,
                        sensor_id="sim:test", background_rgb=rgb.copy(),
                        truth=GroundTruth(7, 0.1, -0.2, 1.5))


def test_roundtrip(tmp_path):
    f = _frame()
    p = save_frame(f, tmp_path / "f.npz")
    g = load_frame(p)
    assert np.array_equal(g.rgb, f.rgb) and np.array_equal(g.depth_mm, f.depth_mm)
    assert g.mm_per_px == f.mm_per_px and g.sensor_id == "sim:test" and g.truth == f.truth


def test_refuses_wrong_dtype(tmp_path):
    f = _frame()
    np.savez(tmp_path / "bad.npz", rgb=f.rgb.astype(np.float32), depth_mm=f.depth_mm,
             mm_per_px=0.0634, timestamp_s=0.0, sensor_id="x")
    with pytest.raises(TacpatError, match="'rgb' must be"):
        load_frame(tmp_path / "bad.npz")


def test_refuses_unknown_key_and_non_npz(tmp_path):
    f = _frame()
    np.savez(tmp_path / "bad.npz", rgb=f.rgb, depth_mm=f.depth_mm, mm_per_px=0.0634,
             timestamp_s=0.0, sensor_id="x", extra=1)
    with pytest.raises(TacpatError, match="unknown key"):
        load_frame(tmp_path / "bad.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(TacpatError, match="not a readable"):
        load_frame(tmp_path / "junk.npz")


def test_point_cloud_is_in_mm_with_depth_negative_z():
    f = _frame()
    pts = f.point_cloud_mm(min_depth_mm=0.1)
    assert pts.shape == (40 * 20, 3)
    assert np.allclose(pts[:, 2], -0.2)
    assert np.allclose(pts[:, 0].mean(), mm_from_px(np.array([159.5, 119.5]), (240, 320), 0.0634)[0])


def test_pixel_convention_centre_and_axes():
    shape = (240, 320)
    assert np.allclose(px_from_mm(np.zeros(2), shape, 0.05), [159.5, 119.5])
    assert np.allclose(px_from_mm(np.array([1.0, 0.0]), shape, 0.05), [179.5, 119.5])
    # a triangle pointing to +x shows to the right of centre; rotation by 90 deg sends it down (+v)
    tri = np.array([[[0.0, -0.5], [2.0, 0.0], [0.0, 0.5]]])
    m0 = rasterize_mask(tri, 0.05, shape)
    m90 = rasterize_mask(tri, 0.05, shape, theta_deg=90.0)
    v0, u0 = np.nonzero(m0)
    v9, u9 = np.nonzero(m90)
    assert u0.mean() > 160 and abs(v0.mean() - 119.5) < 1
    assert v9.mean() > 120 and abs(u9.mean() - 159.5) < 1


def test_old_frame_without_depth_kind_loads_as_exact(tmp_path):
    f = _frame()
    # exactly the keys a frame file had before depth_kind / true_depth_mm existed
    np.savez(tmp_path / "old.npz", rgb=f.rgb, depth_mm=f.depth_mm, mm_per_px=np.float64(0.0634),
             timestamp_s=np.float64(1.0), sensor_id=np.str_("sim:gelsight_mini"),
             background_rgb=f.rgb, true_pattern_id=np.int64(7), true_x_mm=np.float64(0.1),
             true_y_mm=np.float64(-0.2), true_theta_deg=np.float64(1.5))
    g = load_frame(tmp_path / "old.npz")
    assert g.depth_kind == "exact" and g.true_depth_mm is None
    assert np.array_equal(g.depth_mm, f.depth_mm) and g.truth == GroundTruth(7, 0.1, -0.2, 1.5)


def test_signed_reconstructed_depth_and_true_depth_roundtrip(tmp_path):
    f = _frame()
    signed = f.depth_mm - np.float32(0.05)          # a recess reads below the face: negative
    true = np.abs(f.depth_mm) + np.float32(0.5)
    r = TactileFrame(rgb=f.rgb, depth_mm=signed, mm_per_px=0.0634, timestamp_s=0.0, sensor_id="x",
                     depth_kind="reconstructed", true_depth_mm=true)
    g = load_frame(save_frame(r, tmp_path / "r.npz"))
    assert g.depth_kind == "reconstructed" and (g.depth_mm < 0).any()
    assert np.array_equal(g.depth_mm, signed) and np.array_equal(g.true_depth_mm, true)


def test_refuses_nan_depth_and_bad_depth_kind(tmp_path):
    f = _frame()
    depth = f.depth_mm.copy()
    depth[3, 4] = np.nan
    np.savez(tmp_path / "nan.npz", rgb=f.rgb, depth_mm=depth, mm_per_px=0.0634, timestamp_s=0.0,
             sensor_id="x")
    with pytest.raises(TacpatError, match=r"nan\.npz: 'depth_mm' has 1 non-finite value"):
        load_frame(tmp_path / "nan.npz")
    with pytest.raises(TacpatError, match="'depth_mm' has 1 non-finite"):
        TactileFrame(rgb=f.rgb, depth_mm=depth, mm_per_px=0.0634, timestamp_s=0.0, sensor_id="x")
    np.savez(tmp_path / "kind.npz", rgb=f.rgb, depth_mm=f.depth_mm, mm_per_px=0.0634,
             timestamp_s=0.0, sensor_id="x", depth_kind="guessed")
    with pytest.raises(TacpatError, match="'depth_kind' must be one of"):
        load_frame(tmp_path / "kind.npz")
    np.savez(tmp_path / "td.npz", rgb=f.rgb, depth_mm=f.depth_mm, mm_per_px=0.0634,
             timestamp_s=0.0, sensor_id="x", true_depth_mm=np.zeros((2, 2), np.float32))
    with pytest.raises(TacpatError, match="'true_depth_mm' must be"):
        load_frame(tmp_path / "td.npz")
