"""The seed's letter grade of a Track Alpha result, and the order used to pick the best checkpoint.

The thresholds and strings are the seed's, verbatim; rates are computed on the host from episode
counts in float64 (90 of 100 episodes is exactly 0.90), so the boundaries are exact.
"""

from __future__ import annotations

from collections.abc import Mapping

# (letter, minimum completion rate, maximum crash rate or None, the seed's grade string)
GRADE_TABLE: tuple[tuple[str, float, float | None, str], ...] = (
    ("S", 0.90, 0.10, "S — Competition-ready 🏆"),
    ("A", 0.70, 0.25, "A — Strong ✅"),
    ("B", 0.45, 0.45, "B — Decent, needs tuning 🔧"),
    ("C", 0.20, None, "C — Learning 📈"),
)
GRADE_D = "D — Early stage 🌱"
GRADE_LETTERS = ("S", "A", "B", "C", "D")  # best first
GRADE_STRINGS = {letter: text for letter, _, _, text in GRADE_TABLE} | {"D": GRADE_D}


def grade(completion_rate: float, crash_rate: float) -> str:
    """The seed's grade string for a completion rate and a crash rate (both fractions in [0, 1])."""
    for _, min_completion, max_crash, text in GRADE_TABLE:
        if completion_rate >= min_completion and (max_crash is None or crash_rate <= max_crash):
            return text
    return GRADE_D


def grade_letter(completion_rate: float, crash_rate: float) -> str:
    """Just the letter ("S" ... "D") of `grade`."""
    return grade(completion_rate, crash_rate)[0]


def rank_key(kpis: Mapping[str, object]) -> tuple[int, float, float]:
    """Sort key for KPI dicts, smaller is better: grade, then completion rate, then mean lap time.

    Training keeps the checkpoint with the smallest key. A result with no completed lap has no
    lap time and sorts after any result with one at the same grade and completion.
    """
    letter = str(kpis["grade"])[0]
    lap = kpis.get("mean_lap_time_s")
    lap_s = float(lap) if lap is not None else float("inf")
    return (GRADE_LETTERS.index(letter), -float(kpis["completion_rate"]), lap_s)
