"""The report's blockage section: what the model and the filters did while the line of sight
was blocked, beside the same frames with nobody in the way."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from simulator_client.blockage import BLOCKED_DB, Crossing
from simulator_client.records import RunKey, RunRecord
from simulator_client.scores import KALMAN_LABEL, blockages, by_key, grid_axes, tuned_vs_raw
from simulator_client.world import load_case

_ASSUMPTIONS = (
    "The person is a {width:g} m x {height:g} m absorbing screen walking at {speed:g} m/s "
    "along a line outside the arena's near wall, crossing the line from the robot to the "
    "array's centre at the world's stated time ({times}) and in the room for {in_view:g} s "
    "around it; {cabinets}. Only the line of sight is blocked (Fresnel-Kirchhoff diffraction "
    "round the screen's sides and over its top); the reflections and scatterers are kept. Same "
    "seeds as the unblocked runs: a frame with nobody in the way is the unblocked one. A frame "
    f"is *blocked* when its line-of-sight power, averaged over the antennas used, is down by "
    f"{BLOCKED_DB:g} dB or more. The /locate answers say whether the gate accepted each fix, "
    "not which of the bundle's experts weighed it, so the noise expert's share of the "
    "blocked frames is not known from them."
)


def _assumptions(cases: Sequence[str]) -> str:
    """The assumptions, with the worlds' own figures."""
    events = {c: load_case(c).blockage for c in cases}
    people = {c: Crossing.from_json(e["person"]) for c, e in events.items() if "person" in e}
    first = next(iter(people.values()), Crossing(0.0, 0.0, 0.0, 0.0))
    return _ASSUMPTIONS.format(
        width=first.width_m,
        height=first.height_m,
        speed=first.speed_m_s,
        in_view=first.in_view_s,
        times=", ".join(f"{c} {p.t_s:g} s" for c, p in people.items()) or "none here",
        cabinets=", ".join(
            f"the cabinet stands for good outside {c}'s near wall (the route is unchanged)"
            for c, e in events.items()
            if "cabinet" in e
        )
        or "no world here has a cabinet",
    )


def _mean(values: np.ndarray) -> str:
    return "—" if len(values) == 0 else f"{float(np.mean(values)):.1f}"


def blockage_table(records: Sequence[RunRecord], blockage: str) -> str:
    """Per (case, noise, antennas): blocked frames; the raw error on them without and with the
    blockage; each filter's error on them and over the whole run; the tuned gate's rejections."""
    _, noises, antennas, kalman = grid_axes(records)
    filters = [k for k in kalman if k != "off"]
    idx = by_key(records)
    head = ["case", "noise", "antennas", "blocked frames", "raw unblocked mm", "raw mm"]
    head += [f"{KALMAN_LABEL[k]} mm" for k in filters]
    head += ["raw mm (run)", *(f"{KALMAN_LABEL[k]} mm (run)" for k in filters)]
    head += ["tuned rejected (blocked)", "tuned rejected (run)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    cases = sorted({r.key.case for r in records if r.key.blockage == blockage})
    for case in cases:
        for noise in noises:
            for n in antennas:
                raw = idx.get(RunKey(case, noise, n, "off", blockage))
                if raw is None or raw.blocked is None:
                    continue
                mask = raw.blocked
                plain = idx.get(replace(raw.key, blockage="none"))
                runs = [idx.get(replace(raw.key, kalman=k)) for k in filters]
                row = [case, noise, str(n), f"{int(mask.sum())} of {len(mask)}"]
                row.append("—" if plain is None else _mean(plain.errors_mm("raw")[mask]))
                row.append(_mean(raw.errors_mm("raw")[mask]))
                row += ["—" if r is None else _mean(r.errors_mm()[mask]) for r in runs]
                row.append(_mean(raw.errors_mm("raw")))
                row += ["—" if r is None else _mean(r.errors_mm()) for r in runs]
                tuned = idx.get(replace(raw.key, kalman="tuned"))
                rejected = None if tuned is None else tuned.accepted == 0
                row += (
                    ["—", "—"]
                    if rejected is None
                    else [f"{int(rejected[mask].sum())}", f"{int(rejected.sum())}"]
                )
                lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def blockage_section(records: Sequence[RunRecord]) -> list[str]:
    """The section (empty when the grid has no blockage)."""
    blocked = [b for b in blockages(records) if b != "none"]
    if not blocked:
        return []
    out = ["", "## Blockage events", "", _assumptions(sorted({r.key.case for r in records}))]
    for b in blocked:
        ok, total, _ = tuned_vs_raw([r for r in records if r.key.blockage == b])
        out += [
            "",
            f"### Blocked by the {b}",
            "",
            "Mean error (mm) over the blocked frames (the raw one also on the same frames of "
            "the unblocked run), then over the whole run; the tuned filter's gate rejections.",
            "",
            blockage_table(records, b),
        ]
        if total:
            out += ["", f"Tuned filter at or below the raw error in {ok} of {total} cells."]
    return out
