"""``hynn models health``: each served model version's live calibration beside what its bundle
measured on its test rows, and a verdict, from ``GET /models`` (HTTP only).

The live figures are the service's window of the model's latest accepted fixes (mean NIS, the
share inside the 95 % ellipse), and the verdict and its limits are the service's own (the same
as its NIS-drift alert's); the test figures are the manifest's ``test_metrics.uncertainty``
(the shares of test rows inside the stated 1- and 2-sigma ellipses) and, after ``hynn
site-check --record``, its survey's 95 % share. Exit status: 0 when no current version drifts
(it fits, or has too few fixes to tell), 1 when one does, 2 when the service cannot be asked. A
version a swap replaced stays in the table with its last window, but no longer decides the
status: the version that now serves new sessions does.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

#: How a verdict reads in the table.
_VERDICTS = {"fits": "fits", "drifting": "DRIFTING", "too_few_fixes": "too few fixes"}
_COLUMNS = ("model", "current", "fixes", "mean NIS", "inside 95 %", "test", "verdict")


def drifting(models: list[dict[str, Any]]) -> list[str]:
    """The ``model@version`` of every current version whose window drifts."""
    return [
        _name(m)
        for m in models
        if m.get("current") and (m.get("live_calibration") or {}).get("verdict") == "drifting"
    ]


def health_rows(models: list[dict[str, Any]]) -> list[tuple[str, ...]]:
    """A row of :data:`_COLUMNS` per model version."""
    rows: list[tuple[str, ...]] = []
    for m in models:
        live = m.get("live_calibration")
        figures = ("0", "–", "–", "no fixes yet")
        if live:
            verdict = _VERDICTS.get(live["verdict"], live["verdict"])
            figures = (
                str(live["fixes"]),
                f"{live['mean_nis']:.2f}",
                f"{100 * live['inside_95']:.0f} %",
                verdict,
            )
        current = "yes" if m.get("current") else "no"
        rows.append((_name(m), current, *figures[:3], test_figures(m), figures[3]))
    return rows


def test_figures(model: dict[str, Any]) -> str:
    """What the bundle's manifest says of its stated errors on rows it was not trained on."""
    metrics = model.get("test_metrics") or {}
    parts = []
    cover = metrics.get("uncertainty")
    if cover and "within_1_sigma" in cover:
        parts.append(
            f"{100 * cover['within_1_sigma']:.0f} / {100 * cover['within_2_sigma']:.0f} % "
            f"within 1 / 2 sigma ({100 * cover['expected_1_sigma']:.0f} / "
            f"{100 * cover['expected_2_sigma']:.0f} expected)"
        )
    survey = metrics.get("site_survey")
    if survey and "within_95_ellipse" in survey:
        parts.append(f"survey {100 * survey['within_95_ellipse']:.0f} % inside 95 %")
    return "; ".join(parts) or "states no error"


def limits_line(models: list[dict[str, Any]]) -> str | None:
    """The service's drift limits, as it judged the windows by them."""
    for m in models:
        live = m.get("live_calibration")
        if live:
            lim = live["limits"]
            low, high = lim["mean_nis_range"]
            return (
                f"drifting: mean NIS outside [{low:g}, {high:g}] ({lim['expected_mean_nis']:g} "
                f"while the stated errors hold) or under {100 * lim['min_inside_95']:.0f} % "
                f"inside the 95 % ellipse ({100 * lim['expected_inside_95']:.0f} % expected), "
                f"over at least {lim['min_fixes']} accepted fixes"
            )
    return None


def format_health(models: list[dict[str, Any]]) -> str:
    """The table, then the limits it was judged by."""
    rows = [_COLUMNS, *health_rows(models)]
    widths = [max(len(r[i]) for r in rows) for i in range(len(_COLUMNS))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    limits = limits_line(models)
    return "\n".join([*lines, *([limits] if limits else [])])


def models_health_command(args: argparse.Namespace) -> int:
    from simulator_client.client import LocateClient
    from simulator_client.commands import api_key_of
    from simulator_client.messages import ServiceError

    try:
        with LocateClient(args.url, api_key=api_key_of(args), timeout_s=args.timeout) as client:
            models = client.models()
    except ServiceError as exc:
        print(f"hynn models health: error: {exc}", file=sys.stderr)
        return 2
    print(format_health(models))
    return 1 if drifting(models) else 0


def _name(model: dict[str, Any]) -> str:
    return f"{model['model_id']}@{model['version']}"
