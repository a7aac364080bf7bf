"""Blockage events: the person blocks only while it crosses, the cabinet's world, the option's
parsing, and the report's blocked rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from csi.channel import ChannelModel
from csi.noise import PolarNoise
from csi.store import CsiStore
from hynn.cli import build_parser
from simulator_client.blockage import blocker_sets, cabinet_of, los_power
from simulator_client.csi_source import ChannelCsi, DatasetCsi
from simulator_client.experiment import ExperimentConfig, make_frames
from simulator_client.records import RunKey, RunRecord
from simulator_client.report import markdown, mean_error_table, write_report
from simulator_client.robot import epuck2
from simulator_client.route import simulate
from simulator_client.world import load_case


def _noise(n_antennas: int, level: str) -> PolarNoise:
    return PolarNoise((0.0, 2.0), level)


def test_the_person_blocks_the_line_of_sight_only_while_it_crosses() -> None:
    """Same seeds: frames before and after the person is in the room are the unblocked ones
    bit for bit; the blocked frames, about a second of them, around the stated time, have
    less line-of-sight power."""
    route, source = simulate("TC1"), ChannelCsi(ChannelModel())
    config = ExperimentConfig(cases=("TC1",), antennas=(8,), blockage=("none", "person"))
    plain = make_frames(route, source, config, 8, "low", _noise)
    person = make_frames(route, source, config, 8, "low", _noise, "person")
    crossing = load_case("TC1").blockage["person"]
    away = np.abs(plain.t_s - crossing["t_s"]) > crossing["in_view_s"] / 2
    np.testing.assert_array_equal(person.features[away], plain.features[away])
    assert not (person.features[~away] == plain.features[~away]).all(axis=1).any()
    assert plain.blocked is None and person.los_power is not None and person.blocked is not None
    blocked_s = person.t_s[person.blocked]
    assert 0.8 <= len(blocked_s) / 5 <= 2.0  # 5 frames/s for 8 antennas
    assert abs(blocked_s.mean() - crossing["t_s"]) < 0.5
    assert (person.los_power[away] == 1).all() and (person.los_power[person.blocked] < 0.5).all()


def test_the_cabinet_world_loads_and_its_route_keeps_clear_of_it() -> None:
    """TC2's cabinet stands outside the arena: the route is the one without it, its body never
    touches the cabinet, and the cabinet shadows some of the route but not all of it."""
    case = load_case("TC2")
    assert case.blockages == ("none", "cabinet", "person")
    assert load_case("TC1").blockages == ("none", "person")
    cabinet = cabinet_of(case.blockage["cabinet"])
    route = simulate(case)
    half = np.array([cabinet.width_m / 2, 0.2])  # its footprint, 0.4 m deep
    gap = np.abs(route.xy_m - (cabinet.x_m, cabinet.y_m)) - half
    assert (np.linalg.norm(np.maximum(gap, 0), axis=1) > epuck2().body_radius_m).all()
    sets = blocker_sets(case.blockage, "cabinet", route.t_s, route.xy_m, "ULA")
    power = los_power(route.xy_m, sets, "ULA", 8)
    assert 0.2 < (power < 0.5).mean() < 0.9
    with pytest.raises(ValueError, match="no cabinet"):
        blocker_sets(load_case("TC1").blockage, "cabinet", route.t_s, route.xy_m, "ULA")


def test_measured_frames_cannot_be_blocked(tiny_store: CsiStore) -> None:
    source = DatasetCsi(tiny_store)
    xy = tiny_store.xy_mm[:2]
    sets = blocker_sets(load_case("TC2").blockage, "cabinet", np.zeros(2), xy / 1e3, "ULA")
    with pytest.raises(ValueError, match="cannot be synthesised"):
        source.csi(xy, 8, np.random.default_rng(0), sets)
    assert source.csi(xy, 8, np.random.default_rng(0), [(), ()]).shape == (2, 8, 100)


def test_the_blockage_option_and_the_grid_it_makes() -> None:
    parse = build_parser().parse_args
    assert parse(["simulate"]).blockage == ["none"]
    assert parse(["simulate", "--blockage", "person", "cabinet"]).blockage == ["person", "cabinet"]
    with pytest.raises(SystemExit):
        parse(["simulate", "--blockage", "wall"])
    config = ExperimentConfig(antennas=(8,), noise_levels=("none",), blockage=("cabinet",))
    assert {(k.case, k.blockage) for k in config.run_keys()} == {("TC2", "cabinet")}
    with pytest.raises(ValueError, match="none of the cases"):
        ExperimentConfig(cases=("TC1",), blockage=("cabinet",))
    with pytest.raises(ValueError, match="unknown blockage"):
        ExperimentConfig(blockage=("wall",))


def _run(kalman: str, blockage: str, err_m: float, blocked_err_m: float) -> RunRecord:
    """Ten frames at 1 frame/s, frames 4-5 blocked; errors to the east of the truth."""
    n = 10
    blocked = np.zeros(n, dtype=bool)
    blocked[4:6] = blockage != "none"
    truth = np.stack([np.linspace(-1.3, -0.3, n), np.full(n, 3.4)], 1)
    est = truth + np.stack([np.where(blocked, blocked_err_m, err_m), np.zeros(n)], 1)
    filtered = kalman != "off"
    accepted = np.where(blocked, 0, 1) if filtered else np.full(n, -1)
    return RunRecord(
        key=RunKey("TC1", "none", 8, kalman, blockage),
        t_s=np.arange(n, dtype=float),
        true_xy_m=truth,
        raw_xy_m=est if not filtered else truth + (0.1, 0.0),
        filtered_xy_m=est if filtered else np.full((n, 2), np.nan),
        accepted=accepted.astype(np.int8),
        reinitialised=np.zeros(n, dtype=bool),
        server_latency_ms=np.full(n, 2.0),
        round_trip_ms=np.full(n, 3.0),
        blocked=blocked if blockage != "none" else None,
    )


def test_the_report_has_blocked_rows_and_the_blocked_frames_errors() -> None:
    records = [_run(k, "none", 0.1, 0.1) for k in ("off", "tuned")]
    records += [_run("off", "person", 0.1, 0.5), _run("tuned", "person", 0.05, 0.2)]
    table = mean_error_table(records, "TC1").splitlines()
    assert table[0].startswith("| blockage | noise | Kalman | 8 ours | 8 paper |")
    assert table[4].startswith("| blocked: person | none | off (raw) | 180.0 | — |")
    text = markdown(records, {}, [])
    assert "## Blockage events" in text and "noise expert's share" in text
    # raw on the blocked frames: 100 mm unblocked, 500 mm blocked; tuned 200 mm, rejected both
    row = "| TC1 | none | 8 | 2 of 10 | 100.0 | 500.0 | 200.0 | 180.0 | 80.0 | 2 | 2 |"
    assert row in text
    assert "Tuned filter at or below the raw error in 1 of 1 cells." in text
    plain = mean_error_table(records[:2], "TC1").splitlines()
    assert plain[0].startswith("| noise | Kalman |")  # no blockage column without blockage


def test_a_grid_of_blocked_runs_only_is_plotted(tmp_path: Path) -> None:
    """``hynn simulate --blockage person`` runs no unblocked run: its error plot shows the
    blocked ones, not an empty figure without a legend."""
    records = [_run(k, "person", 0.1, 0.5) for k in ("off", "tuned")]
    report = write_report(records, tmp_path, {"csi": "SYNTHETIC test frames", "url": "none"})
    assert (tmp_path / "error_TC1.png").stat().st_size > 0
    assert "## Blockage events" in report.read_text()
