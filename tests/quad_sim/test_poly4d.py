"""Crazyflie piecewise polynomials: exact on polynomial data, accurate and smooth through snap on
flight references, the crazyswarm CSV layout, and flown in quad_sim like the original."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

import quad_sim
from quad_sim.poly4d import CSV_HEADER, Poly4D, fit, piece_breaks
from quad_sim.reference import figure_eight


def _samples(ref):
    t = ref.t - ref.t[0]
    return (t, np.column_stack([ref.x, np.unwrap(ref.yaw)]), np.column_stack([ref.x_dot, ref.yaw_dot]),
            np.column_stack([ref.x_ddot, ref.yaw_ddot]))


def test_a_single_polynomial_is_fitted_exactly():
    """Data that is one degree-7 polynomial per axis: every piece reproduces it (an identity)."""
    rng = np.random.default_rng(0)
    c = rng.normal(size=(4, 8)) / np.arange(1, 9) ** 2
    t = np.linspace(0.0, 2.0, 201)
    val = lambda k: np.stack([np.polyval(np.polyder(ci[::-1], k), t) if k else np.polyval(ci[::-1], t)  # noqa: E731
                              for ci in c], -1)
    p = fit(t, val(0), piece_breaks([0.7, 1.3], 0.4), velocity=val(1), acceleration=val(2))
    assert p.n_pieces == 2 + 4 and p.duration == pytest.approx(2.0)
    for k in range(5):
        np.testing.assert_allclose(p.evaluate(t, k), val(k), atol=1e-8 * 10**k)


def test_figure_eight_fit_is_accurate_and_smooth_through_snap():
    ref = figure_eight(period=4.0, T=8.0)
    t, val, vel, acc = _samples(ref)
    p = fit(t, val, piece_breaks([4.0, 4.0], 0.5), velocity=vel, acceleration=acc)
    assert p.n_pieces == 16
    e0, e1, e2 = (np.abs(p.evaluate(t, k) - v).max(0) for k, v in ((0, val), (1, vel), (2, acc)))
    assert e0[:3].max() <= 1e-3 and math.degrees(e0[3]) <= 0.5  # the bounds, with room
    assert e0[:3].max() <= 1e-5 and e1[:3].max() <= 1e-3 and e2[:3].max() <= 2e-2
    for k in range(5):  # continuous through snap where pieces meet; the 5th derivative may jump
        scale = max(1.0, float(np.abs(p.coeffs[:, :, k]).max()) * math.factorial(k))
        assert p.max_joint_jump(k) <= 1e-7 * scale, k
    for k, v in ((0, val), (1, vel), (2, acc)):  # exact at both ends
        np.testing.assert_allclose(p.evaluate([0.0, t[-1]], k), v[[0, -1]], atol=1e-9)


def test_csv_layout_round_trip_and_errors(tmp_path):
    ref = figure_eight(period=4.0, T=2.0)
    t, val, vel, acc = _samples(ref)
    p = fit(t, val, piece_breaks([2.0], 0.5), velocity=vel, acceleration=acc)
    path = p.to_csv(tmp_path / "traj.csv")
    lines = path.read_text().splitlines()
    assert lines[0] == CSV_HEADER and lines[0].startswith("Duration,x^0,x^1") and lines[0].endswith("yaw^7")
    data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=range(33))  # as crazyswarm's loadcsv reads it
    assert data.shape == (4, 33)
    np.testing.assert_array_equal(data[:, 0], p.durations)
    np.testing.assert_array_equal(data[:, 1:9], p.coeffs[:, 0])  # x^0..x^7 of every piece
    q = Poly4D.from_csv(path)
    np.testing.assert_array_equal(q.coeffs, p.coeffs)
    (tmp_path / "bad.csv").write_text(CSV_HEADER + "\n1.0,2.0\n")
    with pytest.raises(ValueError, match="expected 33 columns"):
        Poly4D.from_csv(tmp_path / "bad.csv")
    with pytest.raises(FileNotFoundError):
        Poly4D.from_csv(tmp_path / "none.csv")
    with pytest.raises(ValueError, match="increasing breaks"):
        fit(t, val, [0.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="NaN"):
        fit(t, val * np.nan, [0.0, 2.0])


def test_exported_pieces_fly_like_the_original():
    ref = figure_eight(period=5.0, T=5.0)
    t, val, vel, acc = _samples(ref)
    p = fit(t, val, piece_breaks([5.0], 0.5), velocity=vel, acceleration=acc)
    quad = quad_sim.Quadrotor.crazyflie()
    a, b = quad_sim.fly(ref, quad), quad_sim.fly(p.reference(0.01), quad)
    assert not a.crashed and not b.crashed
    assert abs(b.rms_position_error - a.rms_position_error) <= max(1e-4, 0.2 * a.rms_position_error)
    np.testing.assert_allclose(b.position[-1], a.position[-1], atol=2e-3)


def test_export_command_writes_a_flyable_csv(tmp_path, capsys):
    from se3gym.cli import main

    out = tmp_path / "traj.csv"
    # the gentle regime: there the piecewise export flies the plan to 0.1 mm (at agility 3.5 to ~1 mm)
    assert main(["export", "--regime", "agile", "--agility", "1", "--waypoints", "2", "--seed", "3", "--fly", "--json", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    res = json.loads(text.strip().splitlines()[-1])
    assert f"wrote {out}" in text and Path(res["csv"]) == out
    assert res["position_error_max"] <= 1e-3 and res["yaw_error_max_deg"] <= 0.5
    assert res["snap_jump_max"] <= 1e-6 and res["pieces"] == Poly4D.from_csv(out).n_pieces
    assert not res["export_crashed"]
    assert abs(res["export_rms_tracking_error"] - res["plan_rms_tracking_error"]) <= 1e-4
    assert main(["export", "--regime", "agile", "--waypoints", "1", "--source", "flown", "--json", "--out", str(tmp_path / "f.csv")]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["source"] == "flown" and res["position_error_max"] <= 1e-3 and not res["align"]
    # the sprint regime exports thrust-aligned plans by default (the same options as se3gym fly) and
    # says so; --no-align the refined ones
    assert main(["export", "--waypoints", "1", "--json", "--out", str(tmp_path / "a.csv")]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["align"] and res["align_fallbacks"] == 0 and res["position_error_max"] <= 1e-3
    assert (res["regime"], res["agility"], res["waypoint_attitude"]) == ("sprint", 4.2, "thrust")
    assert main(["export", "--waypoints", "1", "--no-align", "--json", "--out", str(tmp_path / "r.csv")]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert not res["align"] and res["position_error_max"] <= 1e-3
    assert main(["export", "--max-piece", "0", "--out", str(tmp_path / "x.csv")]) == 2
