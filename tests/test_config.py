from pathlib import Path

import pytest

from tacpat.config import load_line_config
from tacpat.errors import TacpatError


def test_project_config_loads_with_defaults():
    cfg = load_line_config()
    assert cfg.library.grid_rows == 4 and cfg.library.alpha == 0.1
    assert cfg.sensor.backend == "sim"
    assert cfg.resolve(cfg.library.catalog).is_absolute()


def test_unknown_key_names_key_and_file(tmp_path: Path):
    p = tmp_path / "line.yaml"
    p.write_text("sensor:\n  backnd: sim\n")
    with pytest.raises(TacpatError) as err:
        load_line_config(p)
    assert "sensor.backnd" in str(err.value) and str(p) in str(err.value)


def test_wrong_type_names_key(tmp_path: Path):
    p = tmp_path / "line.yaml"
    p.write_text("library:\n  grid_rows: many\n")
    with pytest.raises(TacpatError, match="library.grid_rows"):
        load_line_config(p)


def test_inverted_n_range_is_refused(tmp_path: Path):
    p = tmp_path / "line.yaml"
    p.write_text("library:\n  n_triangles_min: 20\n  n_triangles_max: 10\n")
    with pytest.raises(TacpatError, match="n_triangles_min"):
        load_line_config(p)


def test_missing_file_says_what_to_do(tmp_path: Path):
    with pytest.raises(TacpatError, match="no such config file"):
        load_line_config(tmp_path / "nope.yaml")
