"""Perception: segment -> identify by aligned IoU -> open-set decision -> register (issue 5).

Small sizes and fixed seeds: a 60-pattern slice of the default library, frames from the simulator.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tacpat.config import load_line_config
from tacpat.coordinates import pose_points_mm
from tacpat.errors import TacpatError
from tacpat.frame import TactileFrame, save_frame
from tacpat.library import PatternLibrary, load_library, save_library
from tacpat.pattern import Pattern, rasterize_mask
from tacpat.perception.classify import IndexParams, Scorer, build_index, load_index, save_index
from tacpat.perception.pipeline import get_index, identify_frame
from tacpat.perception.register import register
from tacpat.perception.segment import ClassicalSegmenter, FastSamSegmenter
from tacpat.sensor.sim import SimParams, render_pattern_press

N_LIB = 60


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """(library, catalog path, config) for a 60-pattern slice, cache in a temp folder."""
    tmp = tmp_path_factory.mktemp("perception")
    base = load_library()
    lib = PatternLibrary(base.table.iloc[:N_LIB].reset_index(drop=True), base.spec)
    catalog = save_library(lib, tmp / "lib.parquet")
    cfg_path = tmp / "line_config.yaml"
    cfg_path.write_text(f"library:\n  catalog: {catalog}\nperception:\n  cache_dir: {tmp / 'cache'}\n")
    cfg = load_line_config(cfg_path)
    lib = load_library(catalog)
    return lib, catalog, cfg, base


# Frames as the line gets them: colour rendered with the real lookup, depth reconstructed from it by
# the sensor's calibration (relative, signed). Perception never reads the frame's true_depth_mm.
def _frame(pattern, x=0.4, y=-0.3, theta=1.5, seed=3, **kw):
    return render_pattern_press(pattern, x, y, theta, seed=seed, **kw)


def test_segmentation_finds_the_imprint_of_the_pattern():
    pat = load_library().patterns[7]
    f = _frame(pat)
    seg = ClassicalSegmenter().segment(f)
    truth = rasterize_mask(pat.triangles_mm, f.mm_per_px, f.shape_hw, 0.4, -0.3, 1.5)
    iou = (seg.mask & truth).sum() / (seg.mask | truth).sum()
    assert seg.reason is None and not seg.incomplete
    # On reconstructed depth the imprint is softer than the engraving (measured 0.75-0.9 over the
    # library, docs/perception.md); a mask from the old absolute rule cannot be made at all.
    assert iou > 0.7


def test_no_contact_is_rejected_with_that_reason(small):
    lib, _, cfg, _ = small
    blank = TactileFrame(rgb=np.zeros((240, 320, 3), np.uint8), depth_mm=np.zeros((240, 320), np.float32),
                         mm_per_px=0.0634, timestamp_s=0.0, sensor_id="test")
    r = identify_frame(blank, lib, config=cfg)
    assert r.status == "rejected" and r.reason == "no contact" and r.pattern_id is None


def test_identifies_library_patterns_on_reconstructed_depth_with_accurate_pose(small):
    # Reconstructed (relative, signed) depth: what the old absolute-depth segmenter could not read
    # at all (0 of 20 in issue 8). Never wrong; most identified; the pose of those accurate.
    lib, _, cfg, _ = small
    results = []
    for k in (0, 5, 11, 17, 29, 41):
        pat = lib.patterns[k]
        f = _frame(pat, seed=k)
        assert f.depth_kind == "reconstructed" and (f.depth_mm < 0).any()
        r = identify_frame(f, lib, config=cfg)
        assert r.status == "rejected" or r.pattern_id == pat.pattern_id, f"{pat.pattern_id} read as {r.pattern_id}"
        if r.identified:
            assert np.hypot(r.x_mm - 0.4, r.y_mm + 0.3) < 0.1
            assert abs(r.theta_deg - 1.5) < 1.0
            assert r.y_ref_mm == pytest.approx(r.y_mm)
            assert r.margin >= cfg.perception.min_margin and 0 <= r.iou_loss < 0.35
            assert set(r.timings_ms) >= {"segment", "classify", "register", "total"}
        results.append(r.identified)
    assert sum(results) >= 4, results


def test_pattern_not_in_the_library_is_never_identified(small):
    lib, _, cfg, base = small
    for k, pat in enumerate(base.patterns[N_LIB:N_LIB + 6]):
        r = identify_frame(_frame(pat, seed=100 + k), lib, config=cfg)
        assert r.status == "rejected", f"foreign pattern {pat.pattern_id} identified as {r.pattern_id}"


def test_candidates_restrict_the_search_and_unknown_ids_are_refused(small):
    lib, _, cfg, _ = small
    pat = lib.patterns[5]
    f = _frame(pat, seed=9)
    r = identify_frame(f, lib, candidates=[pat.pattern_id, lib.patterns[6].pattern_id], config=cfg)
    assert r.identified and r.pattern_id == pat.pattern_id
    # The true pattern not among the candidates: rejected, not assigned to the wrong part.
    r2 = identify_frame(f, lib, candidates=[p.pattern_id for p in lib.patterns[10:20]], config=cfg)
    assert r2.status == "rejected"
    with pytest.raises(TacpatError, match="not in library"):
        identify_frame(f, lib, candidates=[10**9], config=cfg)


class _TwinLibrary:
    """Two ids with the same triangles: no imprint can tell them apart."""

    def __init__(self, pattern):
        self.patterns = [pattern, Pattern(pattern.pattern_id + 10**6, pattern.triangles_mm.copy())]
        self.version = "twins-" + str(pattern.pattern_id)

    def by_id(self, i):
        return next(p for p in self.patterns if p.pattern_id == i)


def test_indistinguishable_patterns_are_rejected_as_ambiguous(small, tmp_path):
    _, _, cfg, base = small
    twins = _TwinLibrary(base.patterns[3])
    index = build_index(twins.patterns, twins.version, 0.0634)
    index.separability()
    r = identify_frame(_frame(base.patterns[3], seed=4), twins, config=cfg, index=index)
    assert r.status == "rejected"
    assert r.reason.startswith(("ambiguous", "no match"))


def test_pattern_partly_outside_the_view_is_flagged_and_never_wrong(small):
    lib, _, cfg, _ = small
    from tacpat.perception.evaluate import outside_fraction

    for k in (2, 30):
        pat = lib.patterns[k]
        f = _frame(pat, x=9.6, y=0.5, theta=-1.0, seed=k)  # the right edge of the 20.3 mm wide view
        assert outside_fraction(pat.triangles_mm, (9.6, 0.5, -1.0), f.shape_hw, f.mm_per_px) > 0.05
        r = identify_frame(f, lib, config=cfg)
        assert r.incomplete
        assert r.status == "rejected" or r.pattern_id == pat.pattern_id


def test_works_at_640x480(small):
    lib, _, cfg, _ = small
    params = SimParams(width_px=640, height_px=480, mm_per_px=0.0295)
    pat = lib.patterns[11]
    r = identify_frame(render_pattern_press(pat, -0.5, 0.8, -2.0, params=params, seed=1), lib, config=cfg)
    assert r.identified and r.pattern_id == pat.pattern_id
    assert np.hypot(r.x_mm + 0.5, r.y_mm - 0.8) < 0.1


def test_index_cache_round_trip_and_keying(small, tmp_path):
    lib, _, cfg, _ = small
    idx = build_index(lib.patterns[:20], "v-test", 0.0634)
    path = save_index(idx, tmp_path / "i.npz")
    again = load_index(path, "v-test", 0.0634, IndexParams())
    assert again is not None and np.array_equal(again.descriptors, idx.descriptors)
    assert load_index(path, "v-other", 0.0634, IndexParams()) is None  # another library version
    assert load_index(path, "v-test", 0.0295, IndexParams()) is None   # another pixel pitch
    cached = get_index(lib, 0.0634, cfg.perception, cfg.resolve(cfg.perception.cache_dir))
    assert cached.has_separability and len(list(cfg.resolve(cfg.perception.cache_dir).glob("perception-*.npz")))


def test_a_first_index_build_says_so_and_how_far_it_is(small, tmp_path):
    # A flow's first run builds the index for minutes: its log must say what it is doing.
    from tacpat.perception import pipeline

    lib, _, cfg, _ = small
    pipeline._INDEX_MEMORY.clear()           # an index built by an earlier test is not a first build
    said = []
    get_index(lib, 0.0634, cfg.perception, tmp_path, echo=said.append)
    assert said[0].startswith(f"building the perception index of library {lib.version}")
    assert any(m.startswith(f"index {len(lib.patterns)}/{len(lib.patterns)} patterns") for m in said)
    assert any(m.startswith(f"separability {len(lib.patterns)}/{len(lib.patterns)}") for m in said)
    assert said[-1].startswith("perception index ready")
    pipeline._INDEX_MEMORY.clear()
    again = []
    get_index(lib, 0.0634, cfg.perception, tmp_path, echo=again.append)   # from the disk cache
    assert again == []
    # Reading a built index takes no lock (a read-only cache stays usable): nothing is written.
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    for f in tmp_path.glob("perception-*.npz"):
        (shipped / f.name).write_bytes(f.read_bytes())
    pipeline._INDEX_MEMORY.clear()
    get_index(lib, 0.0634, cfg.perception, shipped, echo=again.append)
    assert again == [] and sorted(p.name for p in shipped.iterdir()) == sorted(
        f.name for f in tmp_path.glob("perception-*.npz"))


_BUILD_INDEX = """
import json, sys
from tacpat.config import load_line_config
from tacpat.library import load_library
from tacpat.perception.pipeline import get_index
said = []
idx = get_index(load_library(sys.argv[1]), 0.0634, load_line_config().perception, sys.argv[2],
                show_progress=False, echo=said.append)
print(json.dumps({"said": said, "nn_loss": idx.nn_loss.tolist()}))
"""


def test_two_processes_needing_the_same_index_build_it_once(small, tmp_path):
    # Two flows (or test workers) starting on a new library: the second waits for the first's build
    # and loads its file; without the lock both spent the same minutes.
    _, catalog, _, _ = small
    procs = [subprocess.Popen([sys.executable, "-c", _BUILD_INDEX, str(catalog), str(tmp_path)],
                              stdout=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [json.loads(p.communicate(timeout=600)[0]) for p in procs]
    assert all(p.returncode == 0 for p in procs)
    built = [o for o in outs if any(m.startswith("building the perception index") for m in o["said"])]
    assert len(built) == 1, [o["said"][:2] for o in outs]
    assert outs[0]["nn_loss"] == outs[1]["nn_loss"]
    assert len(list(tmp_path.glob("perception-*.npz"))) == 1


def test_library_separability_is_the_closest_other_pattern(small):
    lib, _, cfg, _ = small
    idx = get_index(lib, 0.0634, cfg.perception, cfg.resolve(cfg.perception.cache_dir))
    j = int(np.argmin(idx.nn_loss))
    k = idx.rows([int(idx.nn_id[j])])[0]
    # Brute force over a pose grid, with the same imprint loss both ways (j's sure imprint against
    # k's model, and k's against j's), can not beat the aligned loss by much.
    best = 1.0
    for a, b in ((j, k), (k, j)):
        imprint = idx.sure_mask(a, (200, 200), 0.0, 0.0, 0.0)
        scorer = Scorer(idx, imprint, np.ones_like(imprint))
        best = min(best, min(scorer.loss(b, dx, dy, dt) for dx in np.linspace(-0.6, 0.6, 13)
                             for dy in np.linspace(-0.6, 0.6, 13) for dt in (-2, 0, 2)))
    assert idx.nn_loss[j] <= best + 0.02
    # With the plain IoU (no imprint model) the library's separation is that of the raw masks.
    plain = build_index(lib.patterns, "plain", 0.0634)
    assert plain.model.plain and not idx.model.plain


def test_imprint_model_tolerates_a_lost_narrow_piece_but_not_a_foreign_one(small):
    """The gel hardly enters a narrow recess: its absence costs nothing, imprint beyond the pattern does."""
    lib, _, cfg, _ = small
    idx = get_index(lib, 0.0634, cfg.perception, cfg.resolve(cfg.perception.cache_dir))
    row = 7
    full = rasterize_mask(idx.triangles_mm[row], 0.0634, (200, 200))
    sure = idx.sure_mask(row, (200, 200), 0.0, 0.0, 0.0)
    assert (sure & ~full).sum() == 0 and 0 < sure.sum() < full.sum()
    scorer = Scorer(idx, full, np.ones_like(full))
    assert scorer.loss(row, 0.0, 0.0, 0.0) == 0.0           # the whole pattern imprinted
    scorer = Scorer(idx, sure, np.ones_like(sure))
    assert scorer.loss(row, 0.0, 0.0, 0.0) == 0.0           # only what surely imprints
    blob = full.copy()
    blob[20:40, 20:40] = True                               # imprint where no pattern is
    scorer = Scorer(idx, blob, np.ones_like(blob))
    assert scorer.loss(row, 0.0, 0.0, 0.0) > 0.05


def test_filterreg_recovers_a_small_offset_of_the_library_point_cloud():
    from tacpat.geometry import pattern_point_cloud_mm

    pat = load_library().patterns[12]
    cloud = pattern_point_cloud_mm(pat)
    moved = np.column_stack([pose_points_mm(cloud[:, :2], 0.15, -0.1, 1.0), cloud[:, 2]])
    reg = register(cloud, moved, (0.0, 0.0, 0.0), method="filterreg")
    assert np.hypot(reg.x_mm - 0.15, reg.y_mm + 0.1) < 0.03
    assert abs(reg.theta_deg - 1.0) < 0.3
    # Point-to-point ICP on filled regions barely moves (every point already has a neighbour
    # within half the spacing): it must at least not make the pose worse.
    icp = register(cloud, moved, (0.0, 0.0, 0.0), method="icp_point")
    assert np.hypot(icp.x_mm - 0.15, icp.y_mm + 0.1) <= np.hypot(0.15, 0.1) + 1e-6


def test_fastsam_without_weights_says_what_to_do(tmp_path):
    with pytest.raises(TacpatError, match="weights"):
        FastSamSegmenter(tmp_path / "missing.pt").segment(_frame(load_library().patterns[0]))


def _cli(*args):
    return subprocess.run([str(Path(sys.executable).parent / "tacpat"), *args], capture_output=True, text=True,
                          check=False)


def test_cli_identify_prints_one_json_object(small, tmp_path):
    lib, _, cfg, _ = small
    pat = lib.patterns[9]
    path = save_frame(_frame(pat, seed=5), tmp_path / "f.npz")
    res = _cli("identify", str(path), "--json", "--config", str(cfg.source))
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1
    out = json.loads(lines[0])
    for key in ("status", "reason", "pattern_id", "iou_loss", "margin", "x_mm", "y_mm", "theta_deg",
                "fitness", "timings_ms"):
        assert key in out
    assert out["status"] == "identified" and out["pattern_id"] == pat.pattern_id
    assert {"segment", "classify", "register"} <= set(out["timings_ms"])


def test_cli_identify_bad_inputs_exit_2_with_a_clear_message(small, tmp_path):
    lib, _, cfg, _ = small
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a frame")
    res = _cli("identify", str(bad), "--json", "--config", str(cfg.source))
    assert res.returncode == 2 and "error:" in res.stderr and res.stdout == ""
    good = save_frame(_frame(lib.patterns[0]), tmp_path / "g.npz")
    res = _cli("identify", str(good), "--candidates", "1,x", "--config", str(cfg.source))
    assert res.returncode == 2 and "--candidates" in res.stderr
    res = _cli("identify", str(good), "--library", str(tmp_path / "none.parquet"), "--config", str(cfg.source))
    assert res.returncode == 2 and "no pattern library" in res.stderr
    # the project's config copied elsewhere: its relative catalog path now points into the new folder
    copied = tmp_path / "copied" / "line_config.yaml"
    copied.parent.mkdir()
    copied.write_text((Path(__file__).parents[1] / "line_config.yaml").read_text())
    res = _cli("identify", str(good), "--config", str(copied))
    assert res.returncode == 2 and "relative to the config's folder" in res.stderr and str(copied.parent) in res.stderr


def test_recess_fill_frames_are_identified_with_the_registered_pose_on_the_truth(small):
    # A prescribed recess fill grows the imprint's outline ~0.1 mm beyond the wall: the registered
    # pose was 0.13-0.19 mm / up to 4.5 deg off and such frames were refused ("registration
    # disagrees"); the registration now fits that offset with the pose.
    lib, _, cfg, _ = small
    x, y, theta = 0.4, -0.3, 1.5
    for k, fill in ((5, 0.3), (11, 0.9)):
        pat = lib.patterns[k]
        r = identify_frame(_frame(pat, seed=k, params=SimParams(recess_fill=fill)), lib, config=cfg)
        assert r.identified and r.pattern_id == pat.pattern_id, (fill, r.reason)
        assert np.hypot(r.x_mm - x, r.y_mm - y) < 0.05 and abs(r.theta_deg - theta) < 0.3, (fill, r)


V1_CATALOG = Path(__file__).resolve().parent.parent / "catalogs" / "patterns.parquet"


def v1_around(*pattern_ids: int, every: int = 10) -> PatternLibrary:
    """The paper's library v1 (parts printed with it stay in circulation) cut to these patterns and
    every 10th other one: the twins the decision must keep apart stay in it, and its index builds
    in seconds rather than minutes. Its acceptances come from its own separations, which are never
    closer than the whole library's, so a twin is no easier to refuse here."""
    from tacpat.library.catalog import library_from_rows

    v1 = load_library(V1_CATALOG)
    keep = set(pattern_ids) | set(v1.ids[::every].tolist())
    return library_from_rows(v1.table[v1.table["pattern_id"].isin(keep)], v1.spec)


@pytest.mark.parametrize("pattern_id, twin, pose, blur_mm, seed", [
    (450, 1057, (-0.22845, 1.53049, -2.69740), 0.06, 1083110061),
    (450, 1057, (-0.35851, -2.82084, -0.92281), 0.10, 2146617450),
    (1031, 975, (-2.75615, -2.61971, -2.37415), 0.15, 1852926449),
])
def test_a_pattern_whose_lone_triangle_did_not_imprint_is_not_read_as_its_twin(pattern_id, twin, pose, blur_mm,
                                                                              seed):
    # Grasps of v1's blur campaigns (seed 3) that were read as the twin without the lone triangle
    # while that triangle counted as surely imprinting; now it is only possible (min_sure_piece_mm2).
    # v2 has no such pattern (every piece holds a 0.6 mm disc), so the case lives on v1.
    from dataclasses import replace

    from tacpat.perception.classify import ImprintModel
    from tacpat.perception.pipeline import index_params

    cfg = load_line_config()
    lib = v1_around(pattern_id, twin)
    sure, _ = ImprintModel.of(index_params(cfg.perception)).polygons(lib.by_id(pattern_id).triangles_mm)
    assert len(sure) == 1                               # the lone triangles are not sure
    params = replace(SimParams.from_config(cfg.sensor), blur_sigma_mm=blur_mm)
    r = identify_frame(render_pattern_press(lib.by_id(pattern_id), *pose, params=params, seed=seed), lib, config=cfg)
    assert r.pattern_id != twin
    assert r.status == "rejected" or r.pattern_id == pattern_id


def test_a_weak_press_that_lost_a_quarter_of_the_pattern_is_not_read_as_its_neighbour():
    # v1's press 0.2 mm campaign, seed 0: pattern 194's imprint lost a quarter of it and fitted its
    # library neighbour 481 at loss 0.097-0.104, inside 481's separation; no correct read scores
    # above 0.082.
    from dataclasses import replace

    cfg = load_line_config()
    lib = v1_around(194, 481)
    params = replace(SimParams.from_config(cfg.sensor), press_depth_mm=0.2)
    frame = render_pattern_press(lib.by_id(194), -0.593813, -0.723499, 0.166261, params=params, seed=40714152)
    r = identify_frame(frame, lib, config=cfg)
    assert r.pattern_id != 481
    assert r.status == "rejected" or r.pattern_id == 194
