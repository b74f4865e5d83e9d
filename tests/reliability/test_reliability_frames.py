"""Bad tactile frames: refused by the frame loader, or "rejected" with a reason; never a wrong id.

Written against `identify_frame` and `load_frame` only (the public interface perception and the
sensor keep), so the same tests hold before and after the perception/sensor branches merge. A
frame is either refused where it enters (`TactileFrame` / `load_frame` raise TacpatError naming the
problem) or identification returns status "rejected" with a non-empty reason. Where part of the
true pattern is visible ("half a pattern", a pixel pitch off by a little) the only other allowed
outcome is the *true* pattern.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tacpat.config import load_line_config
from tacpat.errors import TacpatError
from tacpat.frame import TactileFrame, load_frame, save_frame
from tacpat.library import PatternLibrary, load_library, save_library
from tacpat.perception.pipeline import get_index, identify_frame
from tacpat.sensor.sim import SimParams, render_pattern_press

N_LIB = 60


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("frames")
    base = load_library()
    lib = PatternLibrary(base.table.iloc[:N_LIB].reset_index(drop=True), base.spec)
    catalog = save_library(lib, tmp / "lib.parquet")
    cfg_path = tmp / "line_config.yaml"
    cfg_path.write_text(f"library:\n  catalog: {catalog}\nperception:\n  cache_dir: {tmp / 'cache'}\n")
    cfg = load_line_config(cfg_path)
    lib = load_library(catalog)
    index = get_index(lib, 0.0634, cfg.perception, tmp / "cache")
    return lib, cfg, index, tmp


def _outcome(make, lib, cfg, index=None, tmp=None):
    """("refused", message) or ("rejected"/"identified", Identification)."""
    try:
        frame = make()
        if tmp is not None:                       # through the file format as well
            frame = load_frame(save_frame(frame, tmp / "f.npz"))
    except TacpatError as exc:
        assert str(exc), "refusal without a reason"
        return "refused", str(exc)
    r = identify_frame(frame, lib, config=cfg, index=index)
    if r.status == "rejected":
        assert r.reason, "rejected without a reason"
        assert r.pattern_id is None
    return r.status, r


def _blank(h=240, w=320, value=0, depth=0.0):
    return TactileFrame(rgb=np.full((h, w, 3), value, np.uint8),
                        depth_mm=np.full((h, w), depth, np.float32), mm_per_px=0.0634,
                        timestamp_s=0.0, sensor_id="fuzz")


def _with(frame, **kw):
    d = {"rgb": frame.rgb, "depth_mm": frame.depth_mm, "mm_per_px": frame.mm_per_px,
             "timestamp_s": frame.timestamp_s, "sensor_id": frame.sensor_id,
             "background_rgb": frame.background_rgb}
    d.update(kw)
    return TactileFrame(**d)


def test_black_saturated_and_empty_frames_are_rejected(small):
    lib, cfg, index, tmp = small
    cases = {
        "black": lambda: _blank(value=0),
        "saturated": lambda: _blank(value=255),
        "saturated, even press": lambda: _blank(value=255, depth=0.5),
        "no contact": lambda: render_pattern_press(lib.patterns[0], press_depth_mm=0.0, seed=1),
        "frame marked unusable": lambda: TactileFrame(
            rgb=np.zeros((240, 320, 3), np.uint8), depth_mm=np.zeros((240, 320), np.float32),
            mm_per_px=0.0634, timestamp_s=0.0, sensor_id="x", unusable_reason="frame dropped"),
    }
    for name, make in cases.items():
        status, r = _outcome(make, lib, cfg, index, tmp)
        assert status in ("refused", "rejected"), f"{name}: {status} {getattr(r, 'pattern_id', r)}"


def test_nan_depth_and_mismatched_arrays_are_refused_or_rejected(small):
    lib, cfg, index, _tmp = small
    good = render_pattern_press(lib.patterns[3], 0.3, -0.2, 1.0, seed=2)

    def nan_depth():
        d = good.depth_mm.copy()
        d[100:140, 100:200] = np.nan
        return _with(good, depth_mm=d)

    def inf_depth():
        d = good.depth_mm.copy()
        d[0, 0] = np.inf
        return _with(good, depth_mm=d)

    cases = {"NaN depth": nan_depth, "infinite depth": inf_depth,
             "depth of another size": lambda: _with(good, depth_mm=good.depth_mm[:120, :160].copy()),
             "float rgb": lambda: _with(good, rgb=good.rgb.astype(np.float32)),
             "zero pixel pitch": lambda: _with(good, mm_per_px=0.0),
             "NaN pixel pitch": lambda: _with(good, mm_per_px=float("nan"))}
    for name, make in cases.items():
        status, _r = _outcome(make, lib, cfg, index)
        assert status in ("refused", "rejected"), f"{name}: {status}"


def test_two_patterns_in_view_are_never_identified_as_a_third(small):
    lib, cfg, index, _ = small
    a, b = lib.patterns[4], lib.patterns[9]
    fa = render_pattern_press(a, -4.5, 0.0, 0.0, seed=3)
    fb = render_pattern_press(b, 4.5, 0.0, 0.0, seed=4)
    both = _with(fa, depth_mm=np.maximum(fa.depth_mm, fb.depth_mm),
                 rgb=np.minimum(fa.rgb, fb.rgb))
    status, r = _outcome(lambda: both, lib, cfg, index)
    assert status in ("refused", "rejected") or r.pattern_id in (a.pattern_id, b.pattern_id)
    # A part carries one pattern: two imprints must not be accepted as one confidently.
    assert status != "identified", f"two patterns in view identified as {r.pattern_id}"


@pytest.mark.parametrize("x_mm", [8.5, 10.2])
def test_half_a_pattern_is_rejected_or_right(small, x_mm):
    lib, cfg, index, _ = small
    for k in (1, 22):
        pat = lib.patterns[k]
        status, r = _outcome(lambda p=pat, k=k: render_pattern_press(p, x_mm, 0.0, 0.0, seed=k), lib, cfg, index)
        assert status in ("refused", "rejected") or r.pattern_id == pat.pattern_id, \
            f"pattern {pat.pattern_id} half out of view identified as {r.pattern_id}"


def test_wrong_resolution_or_pixel_pitch_is_never_a_wrong_identification(small):
    lib, cfg, _, _ = small
    pat = lib.patterns[7]
    # Rendered at 160 x 120 / 0.1268 mm/px and labelled correctly: any resolution may be read.
    coarse = render_pattern_press(pat, 0.2, 0.1, 0.0, seed=5,
                                  params=SimParams(width_px=160, height_px=120, mm_per_px=0.1268))
    status, r = _outcome(lambda: coarse, lib, cfg)
    assert status in ("refused", "rejected") or r.pattern_id == pat.pattern_id
    # Labelled with the wrong pitch (the imprint looks 30 % too large or small): rejected or right.
    real = render_pattern_press(pat, 0.2, 0.1, 0.0, seed=5)
    for wrong in (0.0634 * 1.3,):
        status, r = _outcome(lambda w=wrong: _with(real, mm_per_px=w), lib, cfg)
        assert status in ("refused", "rejected") or r.pattern_id == pat.pattern_id, \
            f"pitch {wrong:.4f}: identified as {r.pattern_id}, true {pat.pattern_id}"


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), kind=st.sampled_from(["blobs", "noise", "stripes"]))
def test_random_garbage_frames_are_rejected(small, seed, kind):
    lib, cfg, index, _ = small
    rng = np.random.default_rng(seed)
    h, w = 240, 320
    yy, xx = np.mgrid[0:h, 0:w]
    if kind == "blobs":
        depth = np.zeros((h, w), np.float32)
        for _ in range(int(rng.integers(1, 6))):
            cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(5, 60)
            depth = np.maximum(depth, (rng.uniform(0.05, 1.0) * ((xx - cx) ** 2 + (yy - cy) ** 2 < r * r)))
    elif kind == "noise":
        depth = rng.uniform(0, rng.uniform(0.01, 1.0), (h, w))
    else:
        depth = 0.5 * ((xx // int(rng.integers(3, 40))) % 2) * rng.uniform(0.05, 1.0)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    frame = TactileFrame(rgb=rgb, depth_mm=depth.astype(np.float32), mm_per_px=0.0634,
                         timestamp_s=0.0, sensor_id="fuzz")
    status, r = _outcome(lambda: frame, lib, cfg, index)
    assert status in ("refused", "rejected"), f"{kind} garbage identified as {r.pattern_id}"
