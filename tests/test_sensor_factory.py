import pytest

from tacpat.config import load_line_config
from tacpat.errors import TacpatError
from tacpat.sensor import open_sensor
from tacpat.sensor.base import TactileSensor


def test_default_line_uses_the_simulated_sensor():
    sensor = open_sensor(load_line_config())
    assert isinstance(sensor, TactileSensor)
    frame = sensor.capture()
    assert frame.sensor_id.startswith("sim:")
    assert frame.depth_mm.max() == 0.0  # nothing touches the gel yet
    sensor.close()


def test_real_backend_without_device_or_calibration_fails_clearly(tmp_path):
    cfg_file = tmp_path / "line.yaml"
    cfg_file.write_text("sensor:\n  backend: gelsight_mini\n")
    with pytest.raises(TacpatError):
        open_sensor(load_line_config(cfg_file))
