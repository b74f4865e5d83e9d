"""The MCAP recording: Foxglove schemas, chunked and indexed, readable after a SIGKILL."""

import signal
import subprocess
import sys
import textwrap

import numpy as np
from logs_fixtures import FakeResult

from tacpat.frame import TactileFrame
from tacpat.logs.recording import Recording, read_recording, recording_summary


def _frame(value=10):
    rgb = np.full((24, 32, 3), value, np.uint8)
    depth = np.linspace(0.0, 0.4, 24 * 32, dtype=np.float32).reshape(24, 32)
    return TactileFrame(rgb=rgb, depth_mm=depth, mm_per_px=0.0634, timestamp_s=0.0, sensor_id="sim:test")


def test_a_closed_recording_has_foxglove_schemas_an_index_and_the_data(tmp_path):
    path = tmp_path / "run.mcap"
    with Recording(path, {"run_id": "r1", "job": "J"}) as rec:
        rec.image_depth("/camera/depth", np.ones((4, 5), np.float32) * 300.0, "camera")
        rec.point_cloud("/camera/points", np.array([[1000.0, 0, 0], [0, 2000.0, 5.0]]), "base")
        rec.record_part("cube-1", FakeResult("cube-1", "inserted", frame=_frame()))
        rec.record_part("cube-2", FakeResult("cube-2", "rejected", box="REJECT", inserted=False,
                                             reason="margin too small", frame=_frame(20)))
    summary = recording_summary(path)
    assert summary["chunks"] >= 2  # one complete chunk per part at least
    assert {"foxglove.RawImage", "foxglove.PointCloud", "foxglove.FrameTransform",
            "foxglove.Log"} <= set(summary["schemas"])
    msgs = read_recording(path)
    assert len(msgs) == summary["messages"]
    rgb = [m for t, _, m in msgs if t == "/tactile/rgb"]
    assert [m.encoding for m in rgb] == ["rgb8", "rgb8"] and rgb[1].data[0] == 20
    depth = next(m for t, _, m in msgs if t == "/tactile/depth")
    back = np.frombuffer(depth.data, "<f4").reshape(depth.height, depth.width)
    np.testing.assert_array_equal(back, _frame().depth_mm)
    cloud = next(m for t, _, m in msgs if t == "/camera/points")
    assert np.allclose(np.frombuffer(cloud.data, "<f4").reshape(-1, 3)[1], [0, 2.0, 0.005])  # metres
    tf = [m for t, _, m in msgs if t == "/tf"]
    assert {m.child_frame_id for m in tf} >= {"part/cube-1", "part/cube-1/estimated"}
    logs = [m.message for t, _, m in msgs if t == "/decisions"]
    assert logs[0].startswith("cube-1: inserted -> BOX-CUBE") and "margin too small" in logs[1]


def test_after_sigkill_every_completed_part_is_readable(tmp_path):
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import os, signal, sys
        import numpy as np
        sys.path.insert(0, {str(__file__.rsplit('/', 1)[0])!r})
        from logs_fixtures import FakeResult
        from tacpat.logs.recording import Recording
        rec = Recording({str(path)!r})
        for i in range(3):
            rec.image_rgb("/tactile/rgb", np.full((240, 320, 3), i, np.uint8), "sensor")
            rec.record_part(f"part-{{i}}", FakeResult(f"part-{{i}}", "inserted"))
        rec.image_rgb("/tactile/rgb", np.zeros((240, 320, 3), np.uint8), "sensor")  # part in hand
        rec.log("part-3: picking")
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, check=False)
    assert proc.returncode == -signal.SIGKILL
    assert recording_summary(path) is None  # no summary, no footer ...
    msgs = read_recording(path)             # ... yet the three parts are all there
    decisions = [m.message.split(":")[0] for t, _, m in msgs if t == "/decisions"]
    assert decisions == ["part-0", "part-1", "part-2"]
    assert [m.data[0] for t, _, m in msgs if t == "/tactile/rgb"] == [0, 1, 2]
