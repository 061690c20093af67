"""Rerun replay: read the .rrd back with Rerun's own reader and check entities, rows and values."""
from collections import defaultdict

import numpy as np
import pytest
from rerun.chunk import RrdReader

from quad_sim import Disturbance, Quadrotor, fly
from quad_sim import reference as refs
from quad_sim.rerun_log import ENTITIES


@pytest.fixture(scope="module")
def log():
    return fly(refs.figure_eight(T=1.0), Quadrotor.crazyflie())


def read(path):
    rows, static, chunks = defaultdict(int), defaultdict(int), defaultdict(list)
    for c in RrdReader(path).stream().to_chunks():
        (static if c.is_static else rows)[c.entity_path] += c.num_rows
        chunks[c.entity_path].append(c)
    return rows, static, chunks


def column(chunks, entity, name):
    vals = [c.to_record_batch().column(name).to_pylist() for c in chunks[entity] if not c.is_static
            and name in c.to_record_batch().schema.names]
    return [v for part in vals for v in part]


def test_rrd_has_every_entity_with_one_row_per_sample(tmp_path, log):
    wp = np.array([[0, 0, 1.0], [1, 0.5, 1.0]])
    path = log.to_rerun(tmp_path / "sub" / "f8.rrd", waypoints=wp)
    assert path.exists()
    rows, static, chunks = read(path)
    K = len(log)
    for e in ("world/quad", "world/quad/thrust", "plots/position_error", "plots/position_error_norm",
              "plots/twist/omega", "plots/twist/v_body", "plots/rotor_speed", "plots/thrust"):
        assert rows["/" + e] == K, e
    for e in ("world/axes", "world/waypoints", "world/reference_path", "world/flown_path", "world/quad/frame"):
        assert static["/" + e] >= 1, e
    assert set("/" + e for e in ENTITIES) <= set(rows) | set(static)
    assert "/events" not in rows  # no crash, no crash event
    assert any(s.kind == "blueprint" for s in RrdReader(path).blueprints())
    # values survive the round trip
    tr = np.array(column(chunks, "/world/quad", "Transform3D:translation"), dtype=float).reshape(-1, 3)
    np.testing.assert_allclose(tr, log.position, atol=1e-6)  # stored as float32
    w = np.array(column(chunks, "/plots/rotor_speed", "Scalars:scalars"), dtype=float).reshape(-1, 4)
    np.testing.assert_allclose(w, log.rotor_speed, rtol=1e-12)
    (wc,) = chunks["/world/waypoints"]
    np.testing.assert_allclose(np.array(wc.to_record_batch().column("Points3D:positions").to_pylist()[0]), wp)
    t = np.array(column(chunks, "/plots/thrust", "sim_time"))
    assert len(t) == K


def test_several_recordings_in_one_process_and_crash_event(tmp_path, log):
    crash = fly(refs.hover(T=2.0), Quadrotor.crazyflie(), disturbance=Disturbance(wind_force=(5.0, 0, 0)))
    assert crash.crashed
    a = log.to_rerun(tmp_path / "a.rrd")
    b = crash.to_rerun(tmp_path / "b.rrd")
    ra, sa, _ = read(a)
    rb, sb, _ = read(b)
    assert ra["/world/quad"] == len(log) and rb["/world/quad"] == len(crash)
    assert "/world/waypoints" not in sa
    assert rb["/events"] == 1 and "/events" not in ra
