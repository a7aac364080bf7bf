"""The README's results table and the models' NIS are rendered from result files: the table
follows the newest default-bundles file, and a README that drifts from it fails the check."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from benchmarks.grid_nis import nis_by_model
from benchmarks.tables import README_BEGIN, README_END, main, readme, readme_begin, render

PROVENANCE = {
    "command": ["python", "benchmarks/default_bundles.py"],
    "date_utc": "2026-12-24T05:00:00+00:00",
    "git_commit": "0123456789abcdef",
    "git_dirty": False,
    "machine": {"nproc": 2, "cpu": "CPU", "mem_gib": 8.0},
}


def _default_bundles(random_none_8: float) -> dict[str, Any]:
    rows: dict[str, dict[str, float]] = {
        key: {"8": 10.0, "64": 20.0}
        for key in (
            "random_high",
            "random_low",
            "random_medium",
            "spatial_none",
            "int8_random_none",
            "knn_raw_random_none",
            "knn_inputs_random_none",
            "knn_inputs_spatial_none",
            "knn_raw_spatial_none",
            "within_1_sigma_pct",
            "within_2_sigma_pct",
            "tracking_tc1_odometry",
        )
    }
    rows["random_none"] = {"8": random_none_8, "64": 19.0}
    rows["frames_per_s"] = {"8": 2584.4, "64": 2064.0}
    rows["paper_real_data"] = {"8": 164.98, "64": 49.66}
    grid = [
        {"case": "TC1", "noise": "none", "n_antennas": n, "kalman": k, "mean_mm": m, "p90_mm": m}
        for n, k, m in ((8, "off", 49.3), (8, "paper", 29.7), (64, "tuned+odometry", 7.7))
    ]
    return {
        "provenance": PROVENANCE,
        "antennas": [8, 64],
        "steps": [{"command": "hynn demo --data d", "seconds": 61.0}],
        "rows": rows,
        "training_timings_s": {},
        "grid": grid,
    }


def _results(tmp_path: Path, sets: dict[str, dict[str, Any]]) -> Path:
    results = tmp_path / "results"
    for name, body in sets.items():
        (results / "default_bundles" / name).mkdir(parents=True)
        (results / "default_bundles" / name / "default-bundles.json").write_text(json.dumps(body))
    return results


README = f"# x\n\nabove\n{README_BEGIN}\n| stale |\n{README_END}\nbelow\n"


def test_the_readme_table_is_the_newest_result_files(tmp_path: Path) -> None:
    results = _results(
        tmp_path,
        {
            "2026-12-20-aaaaaaa": _default_bundles(99.0),
            "2026-12-24-bbbbbbb": _default_bundles(41.3),
        },
    )
    text = readme(README, results)
    assert text.startswith("# x\n\nabove\n") and text.endswith(f"{README_END}\nbelow\n")
    assert "| stale |" not in text
    assert "| random split, no noise | 41.3 | 19.0 |" in text
    assert "| frames/s, fp32 with micro-batching | 2,584 | 2,064 |" in text
    assert "| the paper's HyNN on the REAL data (its Table 2) | 164.98 | 49.66 |" in text
    assert "99.0" not in text
    assert readme(text, results) == text


def test_a_readme_that_drifts_from_the_files_fails_the_check(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    results = _results(tmp_path, {"2026-12-24-bbbbbbb": _default_bundles(41.3)})
    page, readme_path = tmp_path / "results.md", tmp_path / "README.md"
    readme_path.write_text(README)
    argv = ["--results", str(results), "--page", str(page), "--readme", str(readme_path)]
    assert main(argv) == 0
    assert main([*argv, "--check"]) == 0
    readme_path.write_text(readme_path.read_text().replace("| 41.3 |", "| 40.0 |"))
    assert main([*argv, "--check"]) == 1
    assert str(readme_path) in capsys.readouterr().err


def test_a_readme_without_the_markers_is_an_error(tmp_path: Path) -> None:
    results = _results(tmp_path, {"2026-12-24-bbbbbbb": _default_bundles(41.3)})
    with pytest.raises(SystemExit, match="lacks the lines"):
        readme("# no table here\n", results)


def test_the_default_bundles_section_shows_the_grid_beside_the_paper(tmp_path: Path) -> None:
    page = render(_results(tmp_path, {"2026-12-24-bbbbbbb": _default_bundles(41.3)}))
    assert "- stage: `hynn demo --data d` (61 s)" in page
    assert "| none | off (raw) | 49.3 | 162.32 | - | 40.75 |" in page
    assert "| none | tuned + odometry | - | - | 7.7 | - |" in page
    assert (
        "| random split, noise low / medium / high | 10.0 / 10.0 / 10.0 | 20.0 / 20.0 / 20.0 |"
        in page
    )


METRICS = """\
# TYPE hynn_fix_nis histogram
hynn_fix_nis_bucket{le="1.0",model="ula-8",version="a"} 3.0
hynn_fix_nis_bucket{le="+Inf",model="ula-8",version="a"} 4.0
hynn_fix_nis_sum{model="ula-8",version="a"} 6.0
hynn_fix_nis_count{model="ula-8",version="a"} 4.0
hynn_fix_nis_sum{model="ula-8",version="b"} 10.0
hynn_fix_nis_count{model="ula-8",version="b"} 4.0
hynn_fix_nis_sum{model="ula-64",version="c"} 0.0
hynn_fix_nis_count{model="ula-64",version="c"} 0.0
# TYPE hynn_frames_total counter
hynn_frames_total{model="ula-8"} 9.0
"""


def test_the_mean_nis_pools_a_models_versions_and_skips_models_without_fixes() -> None:
    assert nis_by_model(METRICS) == {"ula-8": {"fixes": 8.0, "mean_nis": 2.0}}


def test_throughput_is_the_best_binary_rate_of_an_fp32_batched_server(tmp_path: Path) -> None:
    from benchmarks.default_bundles import _throughput

    def point(config: str, encoding: str, n: int, rate: float) -> dict[str, Any]:
        return {
            "config": config,
            "encoding": encoding,
            "n_antennas": n,
            "summary": {"frames_per_s": rate},
        }

    points = [
        point("as-running", "binary", 8, 900.0),
        point("as-running", "binary", 8, 1400.0),
        point("as-running", "json", 8, 2000.0),
        point("int8-batched", "binary", 8, 3000.0),
        point("fp32-batched", "binary", 64, 700.0),
    ]
    path = tmp_path / "loadtest.json"
    path.write_text(json.dumps({"points": points}))
    assert _throughput(path) == {8: 1400.0, 64: 700.0}


def test_the_readme_has_the_arrays_trade_off_below_the_default_bundles(tmp_path: Path) -> None:
    """A second generated table: the newest ``array_tradeoff`` file's spatial-split errors."""
    results = _results(tmp_path, {"2026-12-24-bbbbbbb": _default_bundles(41.3)})
    row = {"array": "DIS", "antennas": 16, "none": {"hynn_mm": 73.3, "knn_mm": 261.7}}
    folder = results / "array_tradeoff" / "2026-12-24-ccccccc"
    folder.mkdir(parents=True)
    (folder / "tradeoff.json").write_text(json.dumps({"provenance": PROVENANCE, "rows": [row]}))
    arrays = readme_begin("array_tradeoff")
    text = readme(f"{README}{arrays}\n| stale |\n{README_END}\nend\n", results)
    assert "| random split, no noise | 41.3 | 19.0 |" in text
    assert text.split(arrays, 1)[1].startswith("\n\n| HyNN / k-NN (mm) | 16 antennas |")
    assert "| DIS | 73.3 / 261.7 |" in text and "| stale |" not in text
    assert text.endswith(f"{README_END}\nend\n") and readme(text, results) == text
    with pytest.raises(SystemExit, match="array_tradeoff"):
        readme(README, results)  # a README without the block
