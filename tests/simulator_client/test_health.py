"""``hynn models health``: the table of each model version's live and test figures, and its exit
status (0 when no version drifts, 1 when one does, 2 when the service cannot be asked)."""

from __future__ import annotations

from typing import Any

import pytest

import simulator_client.client as client_module
from hynn.cli import main
from simulator_client.health import drifting, format_health
from simulator_client.messages import ServiceError

LIMITS = {
    "expected_mean_nis": 2.0,
    "expected_inside_95": 0.95,
    "mean_nis_range": [0.5, 3.0],
    "min_inside_95": 0.5,
    "min_fixes": 50,
}
COVER = {
    "within_1_sigma": 0.38,
    "expected_1_sigma": 0.39,
    "within_2_sigma": 0.78,
    "expected_2_sigma": 0.86,
}


def _model(version: str, verdict: str | None, mean_nis: float = 2.0) -> dict[str, Any]:
    live = None
    if verdict is not None:
        live = {"fixes": 1000, "mean_nis": mean_nis, "inside_95": 0.9, "verdict": verdict}
        live["limits"] = LIMITS
    return {
        "model_id": "ula-8",
        "version": version,
        "current": version == "v2",
        "test_metrics": {"uncertainty": COVER},
        "live_calibration": live,
    }


class _Client:
    """A stand-in of LocateClient answering GET /models with ``answer`` (or raising it)."""

    answer: list[dict[str, Any]] | ServiceError = []

    def __init__(self, url: str, **kw: Any) -> None:
        self.kw = kw

    def __enter__(self) -> _Client:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def models(self) -> list[dict[str, Any]]:
        if isinstance(self.answer, ServiceError):
            raise self.answer
        return self.answer


def test_the_table_shows_live_and_test_figures_and_the_limits() -> None:
    models = [_model("v1", "drifting", 6.5), _model("v2", "fits"), _model("v3", None)]
    text = format_health(models)
    lines = text.splitlines()
    assert lines[0].split()[:2] == ["model", "current"]
    assert "ula-8@v1" in lines[1] and "6.50" in lines[1] and "DRIFTING" in lines[1]
    assert "ula-8@v2" in lines[2] and "yes" in lines[2] and lines[2].endswith("fits")
    assert "38 / 78 % within 1 / 2 sigma (39 / 86 expected)" in lines[2]
    assert "no fixes yet" in lines[3]
    assert lines[-1].startswith("drifting: mean NIS outside [0.5, 3] (2 while")
    assert drifting(models) == []  # v1 drifts, but a swap made v2 current
    v2_drifts = [_model("v1", "fits"), _model("v2", "drifting", 6.5)]
    assert drifting(v2_drifts) == ["ula-8@v2"]


@pytest.mark.parametrize(
    ("answer", "code"),
    [
        ([_model("v2", "fits"), _model("v3", "too_few_fixes"), _model("v4", None)], 0),
        ([_model("v1", "drifting", 0.4), _model("v2", "fits")], 0),
        ([_model("v1", "fits"), _model("v2", "drifting", 0.4)], 1),
        (ServiceError(401, "missing API key", "/models"), 2),
    ],
)
def test_the_exit_status_says_whether_a_model_drifts(
    answer: Any, code: int, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(_Client, "answer", answer)
    monkeypatch.setattr(client_module, "LocateClient", _Client)
    assert main(["models", "health", "--url", "http://127.0.0.1:1", "--api-key", "k"]) == code
    out, err = capsys.readouterr()
    assert ("missing API key" in err) == (code == 2)
