"""Report metrics and tables on hand-made records, the frames CSV, and the CLI's bad input."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from csi import paper
from csi.tidy import read_tidy_csv
from hynn.cli import main
from simulator_client.experiment import ExperimentConfig
from simulator_client.records import RunKey, RunRecord, read_frames_csv, write_frames_csv
from simulator_client.report import (
    markdown,
    mean_error_table,
    metric_table,
    wheel_scale_line,
    write_report,
)
from simulator_client.scores import (
    recovered_within,
    recovery_time_s,
    relocalisation_time_s,
    summarise,
    tuned_vs_raw,
)


def _record(key: RunKey, err_m: np.ndarray, kidnap: float | None = None) -> RunRecord:
    """A run whose estimates sit ``err_m`` to the east of the truth, at 1 frame/s."""
    n = len(err_m)
    truth = np.stack([np.linspace(-1.3, -0.3, n), np.full(n, 3.4)], 1)
    est = truth + np.stack([err_m, np.zeros(n)], 1)
    filtered = key.kalman != "off"
    return RunRecord(
        key=key,
        t_s=np.arange(n, dtype=float),
        true_xy_m=truth,
        raw_xy_m=est if not filtered else truth + 0.1,
        filtered_xy_m=est if filtered else np.full((n, 2), np.nan),
        accepted=np.full(n, 1 if filtered else -1, dtype=np.int8),
        reinitialised=np.zeros(n, dtype=bool),
        server_latency_ms=np.full(n, 2.0),
        round_trip_ms=np.full(n, 3.0),
        kidnap_t_s=kidnap,
    )


def test_mean_p90_and_recovery_by_hand() -> None:
    # Before the jump at t = 5 s: 50 mm; then 1 m for 3 frames, 90 mm, 1 m, then 60 mm.
    err = np.array([0.05] * 5 + [1.0, 1.0, 1.0, 0.09, 1.0] + [0.06] * 10)
    rec = _record(RunKey("TC3", "none", 8, "tuned"), err, kidnap=5.0)
    s = summarise(rec)
    assert s.mean_mm == pytest.approx(1000 * err.mean())
    assert s.p90_mm == pytest.approx(np.percentile(1000 * err, 90))
    # Threshold max(100, 2 x 50) = 100 mm; the 90 mm frame at 8 s is not held for 3 frames.
    assert recovery_time_s(rec) == pytest.approx(10.0 - 5.0)
    never = _record(RunKey("TC3", "none", 8, "tuned"), np.array([0.05] * 5 + [1.0] * 5), 5.0)
    assert recovery_time_s(never) is None
    assert recovery_time_s(_record(RunKey("TC1", "none", 8, "off"), err)) is None


def test_relocalisation_takes_its_bar_from_the_raw_fixes() -> None:
    """A track 10 mm off before the jump, whose fixes err 300 mm: back within the fixes'
    accuracy (2 x 300 mm) two frames after the jump, back to its own (max(100, 2 x 10) mm) only
    when it is within 100 mm of the truth for three frames."""
    err = np.array([0.01] * 5 + [1.0, 1.0, 0.2, 0.15, 0.2, 0.2, 0.09, 0.08, 0.07] + [0.05] * 3)
    rec = _record(RunKey("TC3", "high", 8, "tuned+odometry"), err, kidnap=5.0)
    n = len(err)
    truth = rec.true_xy_m
    raw = truth + np.stack([np.full(n, 0.3), np.zeros(n)], 1)  # the fixes: 300 mm east
    rec = dataclasses.replace(rec, raw_xy_m=raw)
    s = summarise(rec)
    assert s.relocalisation_s == pytest.approx(7.0 - 5.0) == relocalisation_time_s(rec)
    assert s.recovery_s == pytest.approx(11.0 - 5.0) == recovery_time_s(rec)
    assert recovery_time_s(rec, bar_from="raw") == s.relocalisation_s
    # the raw fixes are always within their own accuracy
    assert recovery_time_s(rec, which="raw") == pytest.approx(0.0)
    assert recovered_within(s.relocalisation_s, 2.0) and not recovered_within(s.recovery_s, 2.0)
    assert not recovered_within(None, 2.0)
    assert "Re-localisation time" in markdown([rec], {}, [])
    with pytest.raises(ValueError, match="unknown metric"):
        metric_table([rec], "TC3", "recover")  # type: ignore[arg-type]


def test_tables_put_ours_beside_the_papers() -> None:
    records = [
        _record(RunKey("TC1", noise, n, k), np.full(10, e))
        for noise in ("none", "high")
        for n in (8, 64)
        for k, e in (("off", 0.2), ("paper", 0.15), ("tuned", 0.25 if n == 64 else 0.1))
    ]
    table = mean_error_table(records, "TC1").splitlines()
    assert table[0] == "| noise | Kalman | 8 ours | 8 paper | 64 ours | 64 paper |"
    tc1 = paper.ROUTE_MEAN_ERROR_MM["TC1"]
    raw, filtered, high = tc1[("none", False)], tc1[("none", True)], tc1[("high", False)]
    assert table[2] == f"| none | off (raw) | 200.0 | {raw[0]:.2f} | 200.0 | {raw[3]:.2f} |"
    assert table[3] == f"| none | paper | 150.0 | {filtered[0]:.2f} | 150.0 | {filtered[3]:.2f} |"
    assert table[4] == "| none | tuned | 100.0 | — | 250.0 | — |"  # the paper has no tuned rows
    assert table[5].startswith(f"| high | off (raw) | 200.0 | {high[0]:.2f} |")
    assert paper.paper_mean_error("TC1", "high", False, 8) == 381.23
    p90 = metric_table(records, "TC1", "p90").splitlines()
    assert p90[2] == "| none | off (raw) | 200.0 | 200.0 |"
    ok, total, misses = tuned_vs_raw(records)
    assert (ok, total) == (2, 4) and all("64 antennas" in m for m in misses)


def test_frames_csv_round_trip_and_report(tmp_path: Path) -> None:
    records = [
        _record(RunKey("TC3", "low", 16, k), np.linspace(0.01, 0.3, 12), kidnap=6.0)
        for k in ("off", "paper", "tuned")
    ]
    write_frames_csv(records, tmp_path / "frames.csv")
    back = read_frames_csv(tmp_path / "frames.csv")
    assert [r.key for r in back] == [r.key for r in records]
    for a, b in zip(records, back, strict=True):
        np.testing.assert_allclose(a.raw_xy_m, b.raw_xy_m)
        np.testing.assert_array_equal(np.isnan(a.filtered_xy_m), np.isnan(b.filtered_xy_m))
        np.testing.assert_array_equal(a.accepted, b.accepted)
        assert b.kidnap_t_s == 6.0 and summarise(a) == summarise(b)
    report = write_report(back, tmp_path, {"csi": "SYNTHETIC test frames", "url": "none"})
    text = report.read_text()
    assert "SYNTHETIC test frames" in text and "| low | paper | 155.0 | 104.60 |" in text
    assert "Recovery time" in text and "Met in" in text
    for name in ("routes.png", "route_TC3.png", "error_TC3.png", "latency.png"):
        assert (tmp_path / name).stat().st_size > 5_000


def test_config_validates_its_grid() -> None:
    with pytest.raises(ValueError, match="unknown noise level"):
        ExperimentConfig(noise_levels=("loud",))
    with pytest.raises(ValueError, match="Kalman"):
        ExperimentConfig(kalman=("extended",))
    config = ExperimentConfig(cases=("TC1",), antennas=(8, 64), noise_levels=("none",))
    assert len(config.run_keys()) == 2 * 3
    assert config.total_frames() == 3 * (120 + 72)  # 5 and 3 frames/s over 24 s


@pytest.mark.slow  # synthesises a route's frames (the slow client tests run `route` too)
def test_route_writes_the_papers_tidy_table(tmp_path: Path) -> None:
    out = tmp_path / "r.csv"
    argv = ["route", "--case", "TC2", "--antennas", "16", "--rate", "0.5", "--out", str(out)]
    assert main(argv) == 0
    features, xy_mm = read_tidy_csv(out)  # the csi reader accepts it
    assert features.shape == (20, 16 * 200)
    assert xy_mm[0] == pytest.approx([-1361.83, 3947.31])


def test_cli_bad_input_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--csi", "dataset", "--out", str(tmp_path)]) == 2
    assert "needs --store" in capsys.readouterr().err
    assert main(["simulate", "--store", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    assert "no CSI store" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("A1S1Mod,PositionX\n1,2\n")
    assert main(["replay", "--csv", str(bad)]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--rate", "-3"])
    assert exc.value.code == 2


def test_the_wheel_scale_line_reads_each_runs_last_estimate() -> None:
    runs = []
    for last in (0.97, 0.98, 1.01):
        rec = _record(RunKey("TC1", "none", 8, "tuned+odometry"), np.full(4, 0.02))
        rec.wheel_scale = np.array([np.nan, 1.0, 0.99, last])  # NaN before it had odometry
        runs.append(rec)
    plain = _record(RunKey("TC1", "none", 8, "tuned"), np.full(4, 0.02))
    line = wheel_scale_line([*runs, plain], "tuned+odometry")
    assert line is not None
    assert "each of 3 runs (the simulator's: 0.976" in line and "median 0.980" in line
    assert "range 0.970-1.010" in line
    assert wheel_scale_line([plain], "tuned") is None
