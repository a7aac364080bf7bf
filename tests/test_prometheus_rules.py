"""Prometheus's configuration and rules for the compose topology (``docker/prometheus``): promtool
checks the configuration and the rules and runs their unit tests (``docker/prometheus/tests``);
the rules name only metrics the service exports, and the scrape job agrees with the compose file.

promtool is Debian's ``prometheus`` package (``.ci/run`` installs it): without it these tests skip
here and fail in CI.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml

from service.observability import Metrics
from tests.conftest import need

ROOT = Path(__file__).resolve().parents[1]
PROMETHEUS = ROOT / "docker" / "prometheus"
CONFIG = PROMETHEUS / "prometheus.yml"
RULE_FILES = sorted((PROMETHEUS / "rules").glob("*.yml"))
RULE_TESTS = sorted((PROMETHEUS / "tests").glob("*.yml"))
COMPOSE = yaml.safe_load((ROOT / "docker" / "docker-compose.yml").read_text())


def _promtool(*args: str) -> str:
    tool = shutil.which("promtool")
    need(tool is not None, "promtool (apt-get install prometheus; .ci/run installs it)")
    assert tool is not None
    done = subprocess.run([tool, *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout + done.stderr


def _rules() -> list[dict[str, Any]]:
    return [
        rule
        for path in RULE_FILES
        for group in yaml.safe_load(path.read_text())["groups"]
        for rule in group["rules"]
    ]


def _exported_series() -> set[str]:
    """Every series name the service's metrics expose (a histogram's three, a counter's
    ``_total``)."""
    suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count"), "gauge": ("",)}
    return {
        family.name + suffix
        for family in Metrics().registry.collect()
        for suffix in suffixes[family.type]
    }


def test_promtool_checks_the_configuration_and_its_rules() -> None:
    out = _promtool("check", "config", str(CONFIG))
    assert f"{len(RULE_FILES)} rule files found" in out


def test_promtool_checks_the_rules() -> None:
    assert RULE_FILES
    out = _promtool("check", "rules", *map(str, RULE_FILES))
    assert out.count("SUCCESS") == len(RULE_FILES)


def test_promtool_unit_tests_of_the_rules_pass() -> None:
    assert RULE_TESTS
    _promtool("test", "rules", *map(str, RULE_TESTS))


def test_every_alert_is_unit_tested_firing() -> None:
    alerts = {rule["alert"] for rule in _rules() if "alert" in rule}
    assert len(alerts) >= 6
    fired: set[str] = set()
    for path in RULE_TESTS:
        for case in yaml.safe_load(path.read_text())["tests"]:
            fired |= {t["alertname"] for t in case.get("alert_rule_test", []) if t["exp_alerts"]}
    assert alerts <= fired, sorted(alerts - fired)


def test_the_rules_read_only_metrics_the_service_exports() -> None:
    exported = _exported_series()
    assert {"hynn_frames_total", "hynn_fix_nis_count", "hynn_refusals_total"} <= exported
    recorded = {rule["record"] for rule in _rules() if "record" in rule}
    assert all(name.startswith("model:hynn_") for name in recorded)  # level:metric:operations
    for rule in _rules():
        for name in re.findall(r"(?<![\w:])hynn_\w+", rule["expr"]):
            assert name in exported, (name, rule["expr"])
        for name in re.findall(r"\bmodel:hynn_[\w:]+", rule["expr"]):
            assert name in recorded, (name, rule["expr"])
    # The store alert's reason is one the service counts.
    store = next(r for r in _rules() if r.get("alert") == "HynnSessionStoreUnavailable")
    reason = re.search(r'reason="(\w+)"', store["expr"])
    refusals = next(f for f in Metrics().registry.collect() if f.name == "hynn_refusals")
    assert reason is not None and reason.group(1) in refusals.documentation


def test_the_scrape_job_finds_every_replica_of_the_compose_file() -> None:
    config = yaml.safe_load(CONFIG.read_text())
    job = next(j for j in config["scrape_configs"] if j["job_name"] == "hynn-locator")
    locator = COMPOSE["services"]["locator"]
    (dns,) = job["dns_sd_configs"]
    assert dns["names"] == ["locator"] and str(dns["port"]) in locator["expose"]
    assert job["metrics_path"] == "/metrics"
    # several samples in every rate rule's window (the shortest: 1m)
    assert float(job["scrape_interval"].removesuffix("s")) * 4 <= 60
    missing = next(r for r in _rules() if r.get("alert") == "HynnReplicasMissing")
    assert f"== 1) < {locator['deploy']['replicas']}" in missing["expr"]


@pytest.mark.parametrize("path", [CONFIG, *RULE_FILES, *RULE_TESTS], ids=lambda p: p.name)
def test_the_files_are_yaml(path: Path) -> None:
    assert isinstance(yaml.safe_load(path.read_text()), dict)
