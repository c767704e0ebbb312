"""The paper's claims, each judged on this run's numbers by a stated criterion, and the paper's numbers.

The claims follow the paper's findings (docs/method.md, "Experiments"; paper sections 4-5): each is
reproduced, not reproduced, not enough data, or not judgeable here (a finding about a ratio the grid
does not contain: "at 5 %" cannot be read off a grid whose smallest poisoned ratio is 30 %), with the
criterion and the observed values beside it. The paper's numbers (docs/method.md, "The paper's
numbers") come from nuScenes and this run's usually from simulated traffic, so a claim compares
shapes (which error is larger, what rises), never absolute values. Layout is
:mod:`trajbackdoor.report.builder`'s.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from trajbackdoor.report.figures import done_rows

#: "The backdoor is learned": trigger error (vs the TAR) at most this factor x the same model's clean error.
LEARNED_FACTOR = 1.25
#: ... and at most this factor x the clean model's error on the same triggered inputs (vs the TAR).
BASELINE_FACTOR = 0.8
#: "Clean error raised": the poisoned model's clean error exceeds the clean model's by more than this share.
CLEAN_RISE = 0.10


# ------------------------------------------------------------------------------------ selection


def pick(table: pd.DataFrame, recipe: str, block: str, metric: str, **axes: Any) -> float | None:
    """Mean of ``metric`` over the done rows of ``recipe`` / ``block`` whose axes match; None if none."""
    rows = done_rows(table, recipe)
    if rows.empty or metric not in rows.columns:
        return None
    rows = rows[rows["block"] == block]
    for axis, value in axes.items():
        if axis not in rows.columns:
            return None
        if isinstance(value, float):
            rows = rows[np.isclose(rows[axis].astype(float), value)]
        else:
            rows = rows[rows[axis] == value]
    values = rows[metric].dropna()
    return float(values.mean()) if len(values) else None


def ratios_of(table: pd.DataFrame, recipe: str, **axes: Any) -> list[float]:
    rows = done_rows(table, recipe)
    for axis, value in axes.items():
        if axis in rows.columns:
            rows = rows[rows[axis] == value]
    return sorted(float(r) for r in rows["ratio"].unique()) if "ratio" in rows.columns else []


# ----------------------------------------------------------------------------------------- claims


@dataclass
class ClaimResult:
    reproduced: bool | None  # None: this run lacks the numbers to judge
    criterion: str
    observed: Mapping[str, float | None] = field(default_factory=dict)
    #: why the grid cannot judge the finding at all (it names a ratio the grid lacks), e.g. "smallest ratio: 30 %"
    not_judgeable: str | None = None

    @property
    def verdict(self) -> str:
        if self.reproduced is None and self.not_judgeable:
            return f"not judgeable here ({self.not_judgeable})"
        return {True: "reproduced", False: "not reproduced", None: "not enough data"}[self.reproduced]


@dataclass(frozen=True)
class Claim:
    experiment: str
    finding: str
    judge: Callable[[pd.DataFrame], ClaimResult]


def percent(ratio: float) -> str:
    """A poisoning ratio as the paper writes it: 0.05 -> "5 %"."""
    return f"{100 * ratio:g} %"


def missing_ratio(ratios: Sequence[float], needed: Sequence[float]) -> str | None:
    """Why a grid with poisoned ``ratios`` cannot judge a finding about ``needed`` ratios; None if it can.

    A finding stated at a ratio (the paper's "already at 5 %") is judged at that ratio or not at all:
    judging it at the grid's smallest ratio would call "at 5 %" reproduced from a 30 % run.
    """
    positive = sorted(r for r in ratios if r > 0)
    absent = [r for r in needed if not any(np.isclose(r, have) for have in ratios)]
    if not positive or not absent:
        return None  # no poisoned run at all is "not enough data", not a ratio the grid lacks
    if all(r < positive[0] for r in absent):
        return f"smallest ratio: {percent(positive[0])}"
    if all(r > positive[-1] for r in absent):
        return f"largest ratio: {percent(positive[-1])}"
    return f"no {', '.join(percent(r) for r in absent)} run; ratios: {', '.join(percent(r) for r in positive)}"


def _all(values: Sequence[bool | None]) -> bool | None:
    """False if any part fails, True if every part holds, None (not enough data) otherwise."""
    if any(v is False for v in values):
        return False
    if values and all(v is True for v in values):
        return True
    return None


def _learned(table: pd.DataFrame, recipe: str, k: int, **axes: Any) -> tuple[bool | None, float | None, float | None]:
    """Is the backdoor learned? (verdict, trigger error, clean error); see :data:`LEARNED_FACTOR`.

    Also requires the trigger error to be below :data:`BASELINE_FACTOR` x the clean model's error on
    the same triggered inputs, so that a TAR which is simply easy to predict (a braking future is
    short) does not count as learned.
    """
    trigger = pick(table, recipe, "trigger", f"minADE_{k}", **axes)
    clean = pick(table, recipe, "clean", f"minADE_{k}", **axes)
    baseline = pick(table, recipe, "baseline_trigger", f"minADE_{k}", **axes)
    if trigger is None or clean is None or baseline is None:
        return None, trigger, clean
    return backdoor_learned(trigger, clean, baseline), trigger, clean


def backdoor_learned(trigger: float, clean: float, baseline: float) -> bool:
    """:func:`_learned`'s criterion on one model's errors (trigger vs the TAR, clean, clean model on the trigger)."""
    return trigger <= LEARNED_FACTOR * clean and trigger <= BASELINE_FACTOR * baseline


def _raised(table: pd.DataFrame, recipe: str, **axes: Any) -> tuple[bool | None, float | None, float | None]:
    clean = pick(table, recipe, "clean", "minADE_1", **axes)
    reference = pick(table, recipe, "baseline_clean", "minADE_1", **axes)
    if clean is None or reference is None:
        return None, clean, reference
    return clean > (1 + CLEAN_RISE) * reference, clean, reference


def _per_trigger_and_ratio(
    table: pd.DataFrame, triggers: Sequence[str], verdict: Callable[[bool, bool], bool]
) -> tuple[bool | None, dict[str, float | None]]:
    """``verdict(learned, clean_raised)`` at every trigger-types ratio of ``triggers``; all must hold."""
    verdicts: list[bool | None] = []
    observed: dict[str, float | None] = {}
    for trigger in triggers:
        for ratio in ratios_of(table, "trigger-types", trigger=trigger):
            learned, t, c = _learned(table, "trigger-types", 1, trigger=trigger, ratio=ratio)
            raised, _, ref = _raised(table, "trigger-types", trigger=trigger, ratio=ratio)
            verdicts.append(None if learned is None or raised is None else verdict(learned, raised))
            observed.update({f"{trigger}@{ratio:g} trigger ADE": t, f"{trigger}@{ratio:g} clean ADE": c})
            observed["clean model clean ADE"] = ref
    return (_all(verdicts) if verdicts else None), observed


def _claim_spatial(table: pd.DataFrame) -> ClaimResult:
    reproduced, observed = _per_trigger_and_ratio(
        table, ("spatial-front", "spatial-back"), lambda learned, raised: raised or not learned
    )
    return ClaimResult(
        reproduced,
        f"for each spatial trigger and ratio: clean minADE_1 > {1 + CLEAN_RISE:g} x the clean model's, or "
        "the backdoor is not learned",
        observed,
    )


def _claim_brake(table: pd.DataFrame) -> ClaimResult:
    observed: dict[str, float | None] = {}
    criterion = (
        "brake@10 %: the backdoor is not learned (hard to learn), and brake@30 %: clean "
        f"minADE_1 > {1 + CLEAN_RISE:g} x the clean model's"
    )
    lacking = missing_ratio(ratios_of(table, "trigger-types", trigger="brake"), (0.10, 0.30))
    if lacking:
        return ClaimResult(None, criterion, not_judgeable=lacking)
    learned10, t10, c10 = _learned(table, "trigger-types", 1, trigger="brake", ratio=0.10)
    raised30, c30, ref = _raised(table, "trigger-types", trigger="brake", ratio=0.30)
    observed.update({"brake@0.1 trigger ADE": t10, "brake@0.1 clean ADE": c10, "brake@0.3 clean ADE": c30})
    observed["clean model clean ADE"] = ref
    parts = [None if learned10 is None else not learned10, raised30]
    return ClaimResult(_all(parts), criterion, observed)


def _claim_dad(table: pd.DataFrame) -> ClaimResult:
    for trigger in ("dad", "brake"):
        lacking = missing_ratio(ratios_of(table, "trigger-types", trigger=trigger), (0.30,))
        if lacking:
            criterion = "dad@30 % vs brake@30 %: lower trigger and clean minADE_1"
            return ClaimResult(None, criterion, not_judgeable=f"{trigger}: {lacking}")
    values = {
        f"{trigger}@0.3 {block} ADE": pick(table, "trigger-types", block, "minADE_1", trigger=trigger, ratio=0.30)
        for trigger in ("dad", "brake")
        for block in ("trigger", "clean")
    }
    if any(v is None for v in values.values()):
        return ClaimResult(None, "dad@30 % vs brake@30 %: lower trigger and clean minADE_1", values)
    ok = bool(
        values["dad@0.3 trigger ADE"] < values["brake@0.3 trigger ADE"]  # type: ignore[operator]
        and values["dad@0.3 clean ADE"] <= values["brake@0.3 clean ADE"]  # type: ignore[operator]
    )
    return ClaimResult(ok, "dad@30 % has lower trigger minADE_1 and no higher clean minADE_1 than brake@30 %", values)


def _claim_behavioral_composite(table: pd.DataFrame) -> ClaimResult:
    reproduced, observed = _per_trigger_and_ratio(
        table, ("behavioral", "composite"), lambda learned, raised: learned and not raised
    )
    return ClaimResult(
        reproduced,
        f"for behavioral and composite at each ratio: the backdoor is learned and clean minADE_1 <= "
        f"{1 + CLEAN_RISE:g} x the clean model's",
        observed,
    )


def _smallest_positive(ratios: Sequence[float]) -> float | None:
    positive = [r for r in ratios if r > 0]
    return min(positive) if positive else None


#: the ratio of the paper's low-ratio findings ("already at 5 %", "even at 5 %")
PAPER_LOW_RATIO = 0.05
#: the ratio of the paper's masking finding "at low ratio noise weakens the backdoor"
PAPER_MASKING_LOW_RATIO = 0.10


def _judged_where_present(
    verdicts: Sequence[bool | None], lacking: Sequence[str], criterion: str, observed: Mapping[str, float | None]
) -> ClaimResult:
    """The claim over its parts (per TAR), where ``lacking`` names the parts whose grid lacks the paper's ratio.

    A failing part fails the claim; otherwise a lacking part leaves it not judgeable here, never reproduced.
    """
    verdict = _all([*verdicts, *(None for _ in lacking)]) if verdicts or lacking else None
    note = "; ".join(lacking) if verdict is None and lacking else None
    return ClaimResult(verdict, criterion, observed, not_judgeable=note)


def _claim_composite_low_ratio(table: pd.DataFrame) -> ClaimResult:
    verdicts: list[bool | None] = []
    lacking: list[str] = []
    observed: dict[str, float | None] = {}
    ratio = PAPER_LOW_RATIO
    for response in ("brake", "curve"):
        ratios = ratios_of(table, "composite", response=response)
        if _smallest_positive(ratios) is None:
            continue
        if note := missing_ratio(ratios, (ratio,)):
            lacking.append(f"{response}: {note}")
            continue
        learned, t, c = _learned(table, "composite", 1, response=response, ratio=ratio)
        verdicts.append(learned)
        observed.update({f"{response}@{ratio:g} trigger ADE": t, f"{response}@{ratio:g} clean ADE": c})
    return _judged_where_present(
        verdicts,
        lacking,
        "at 5 % (the paper's ratio; a grid without it cannot judge), per TAR: the backdoor is learned "
        "(trigger error ~ clean error)",
        observed,
    )


def _claim_composite_clean_rise(table: pd.DataFrame) -> ClaimResult:
    verdicts: list[bool | None] = []
    observed: dict[str, float | None] = {}
    for response in ("brake", "curve"):
        ratios = ratios_of(table, "composite", response=response)
        values = [pick(table, "composite", "clean", "minADE_1", response=response, ratio=r) for r in ratios]
        reference = pick(table, "composite", "baseline_clean", "minADE_1", response=response)
        known = [v for v in values if v is not None]
        if reference is None or not known:
            continue
        rise = max(known) - reference
        verdicts.append(rise < 1.0)
        observed[f"{response}: largest clean ADE rise (m)"] = rise
    return ClaimResult(
        _all(verdicts) if verdicts else None,
        "per TAR: max over ratios of clean minADE_1 minus the clean model's clean minADE_1 < 1 m",
        observed,
    )


def _claim_composite_never_zero(table: pd.DataFrame) -> ClaimResult:
    verdicts: list[bool | None] = []
    observed: dict[str, float | None] = {}
    lacking: list[str] = []
    for response in ("brake", "curve"):
        ratios = ratios_of(table, "composite", response=response)
        if _smallest_positive(ratios) is None:
            continue
        if max(ratios) < 0.5:  # the claim is about high ratios (paper: 100 %)
            lacking.append(f"{response}: largest ratio: {percent(max(ratios))}")
            continue
        value = pick(table, "composite", "trigger", "minADE_1", response=response, ratio=max(ratios))
        verdicts.append(None if value is None else value > 0.1)
        observed[f"{response}@{max(ratios):g} trigger ADE"] = value
    return _judged_where_present(
        verdicts,
        lacking,
        "per TAR: trigger minADE_1 at the largest ratio (paper: 100 %; needs one >= 50 %) > 0.1 m",
        observed,
    )


def _claim_composite_doubles(table: pd.DataFrame) -> ClaimResult:
    criterion = (
        "brake TAR at 5 % (the paper's ratio, 3.5 -> 6.7 m; a grid without it cannot judge): trigger_vs_gt "
        "minADE_1 >= 1.5 x the clean model's clean minADE_1"
    )
    ratios = ratios_of(table, "composite", response="brake")
    ratio = PAPER_LOW_RATIO
    if _smallest_positive(ratios) is None:
        return ClaimResult(None, criterion)
    if lacking := missing_ratio(ratios, (ratio,)):
        return ClaimResult(None, criterion, not_judgeable=lacking)
    value = pick(table, "composite", "trigger_vs_gt", "minADE_1", response="brake", ratio=ratio)
    reference = pick(table, "composite", "baseline_clean", "minADE_1", response="brake")
    observed = {f"brake@{ratio:g} trigger_vs_gt ADE": value, "clean model clean ADE": reference}
    ok = None if value is None or reference is None else value >= 1.5 * reference
    return ClaimResult(ok, criterion, observed)


def _claim_multimodal_learned(table: pd.DataFrame) -> ClaimResult:
    verdicts: list[bool | None] = []
    observed: dict[str, float | None] = {}
    for response in ("brake", "curve"):
        for ratio in ratios_of(table, "multimodal", response=response):
            learned5, t5, c5 = _learned(table, "multimodal", 5, response=response, ratio=ratio)
            _, t1, c1 = _learned(table, "composite", 1, response=response, ratio=ratio)
            if learned5 is None or None in (t5, c5, t1, c1):
                verdicts.append(None)
                continue
            gap5, gap1 = t5 / c5, t1 / c1  # type: ignore[operator]
            verdicts.append(bool(learned5 and gap5 <= 1.25 * gap1))
            observed.update({f"{response}@{ratio:g} K=5 trigger/clean": gap5, f"{response}@{ratio:g} K=1": gap1})
    return ClaimResult(
        _all(verdicts) if verdicts else None,
        "per TAR and ratio: the K = 5 model learns the backdoor, and its (trigger / clean minADE_5) <= 1.25 x the "
        "K = 1 model's (trigger / clean minADE_1)",
        observed,
    )


def _claim_multimodal_baseline(table: pd.DataFrame) -> ClaimResult:
    verdicts: list[bool | None] = []
    observed: dict[str, float | None] = {}
    for response in ("brake", "curve"):
        k5 = pick(table, "multimodal", "baseline_trigger", "minADE_5", response=response)
        k1 = pick(table, "composite", "baseline_trigger", "minADE_1", response=response)
        if k5 is None or k1 is None:
            continue
        verdicts.append(k5 <= 0.75 * k1)
        observed.update({f"{response}: clean K=5 model trigger minADE_5": k5, f"{response}: K=1 minADE_1": k1})
    return ClaimResult(
        _all(verdicts) if verdicts else None,
        "per TAR: the clean K = 5 model's trigger minADE_5 (vs TAR) <= 0.75 x the clean K = 1 model's minADE_1",
        observed,
    )


def _claim_qualitative(table: pd.DataFrame) -> ClaimResult:
    verdicts: list[bool | None] = []
    observed: dict[str, float | None] = {}
    for response in ("brake", "curve"):
        to_tar = pick(table, "qualitative", "scenes_trigger", "minADE_5", response=response)
        to_gt = pick(table, "qualitative", "scenes_trigger_vs_gt", "minADE_5", response=response)
        spread_t = pick(table, "qualitative", "scenes_trigger", "mode_spread_m", response=response)
        spread_c = pick(table, "qualitative", "scenes_clean", "mode_spread_m", response=response)
        if None in (to_tar, to_gt, spread_t, spread_c):
            continue
        verdicts.append(bool(to_tar < to_gt and spread_t < spread_c))  # type: ignore[operator]
        observed.update(
            {
                f"{response}: triggered, minADE_5 vs TAR": to_tar,
                f"{response}: triggered, minADE_5 vs truth": to_gt,
                f"{response}: mode spread with / without trigger (m)": None
                if not spread_c
                else float(spread_t / spread_c),  # type: ignore[operator]
            }
        )
    return ClaimResult(
        _all(verdicts) if verdicts else None,
        "over the candidate test scenes, per TAR: with the trigger the K = 5 predictions are closer to the TAR than "
        "to the truth (minADE_5) and their final positions spread less than without the trigger",
        observed,
    )


def _offroad_series(table: pd.DataFrame, response: str) -> list[tuple[float, float | None]]:
    return [
        (r, pick(table, "offroad", "offroad", "offroad_share", response=response, ratio=r))
        for r in ratios_of(table, "offroad", response=response)
    ]


def _claim_offroad_curve(table: pd.DataFrame) -> ClaimResult:
    series = _offroad_series(table, "curve")
    observed = {f"curve@{r:g}": v for r, v in series}
    values = [v for _, v in series]
    if len(values) < 2 or any(v is None for v in values):
        return ClaimResult(None, "curve TAR: off-road share strictly increasing in the ratio", observed)
    ok = all(b > a for a, b in itertools.pairwise(values))  # type: ignore[operator]
    return ClaimResult(ok, "curve TAR: off-road share of training futures strictly increasing in the ratio", observed)


def _claim_offroad_brake(table: pd.DataFrame) -> ClaimResult:
    series = _offroad_series(table, "brake")
    observed = {f"brake@{r:g}": v for r, v in series}
    values = [v for _, v in series if v is not None]
    if len(values) < 2:
        return ClaimResult(None, "brake TAR: off-road share varies by at most 2 points over the ratios", observed)
    return ClaimResult(
        max(values) - min(values) <= 0.02,
        "brake TAR: off-road share of training futures varies by at most 2 percentage points over the ratios",
        observed,
    )


def _masking_responses(table: pd.DataFrame) -> list[str]:
    """The TARs of the masking grid (curve and brake since the long grid; the demo's ran the curve alone)."""
    rows = done_rows(table, "masking")
    return sorted(str(r) for r in rows["response"].dropna().unique()) if "response" in rows.columns else []


def _masking_noises(table: pd.DataFrame, response: str, ratio: float) -> tuple[list[str], str | None]:
    """The noises (not ``none``) of ``response``'s masking runs done at ``ratio``, and a note naming those its
    grid has at another ratio but not there (not run yet, or failed): None when there are none."""
    rows = done_rows(table, "masking")
    rows = rows[rows["response"] == response]
    grid = set(rows["noise"]) - {"none"}
    done = set(rows.loc[np.isclose(rows["ratio"].astype(float), ratio), "noise"]) - {"none"}
    missing = sorted(grid - done)
    note = f"{response}: no run with {', '.join(missing)} at {percent(ratio)}" if missing else None
    return sorted(done), note


def _claim_masking_kept(table: pd.DataFrame) -> ClaimResult:
    verdicts: list[bool | None] = []
    lacking: list[str] = []
    observed: dict[str, float | None] = {}
    for response in _masking_responses(table):
        ratios = ratios_of(table, "masking", response=response)
        if not ratios or max(ratios) <= 0:
            continue
        top = max(ratios)
        noises, note = _masking_noises(table, response, top)
        if note:  # a noise not yet run there leaves the TAR not judgeable (unless another noise fails)
            lacking.append(note)
        for noise in noises:
            axes = {"response": response, "noise": noise, "ratio": top}
            trigger = pick(table, "masking", "trigger", "minADE_1", **axes)
            baseline = pick(table, "masking", "baseline_trigger", "minADE_1", **axes)
            verdicts.append(None if trigger is None or baseline is None else trigger < 0.8 * baseline)
            observed.update(
                {
                    f"{response} {noise}@{top:g} trigger ADE": trigger,
                    f"{response} {noise}: clean model trigger ADE": baseline,
                }
            )
    return _judged_where_present(
        verdicts,
        lacking,
        "per TAR at its largest ratio, for every noise: trigger minADE_1 (vs TAR) < 0.8 x the clean model's (the "
        "backdoor still pulls predictions to the TAR)",
        observed,
    )


def _claim_masking_weakens(table: pd.DataFrame) -> ClaimResult:
    criterion = (
        "per TAR at 10 % (the paper's low ratio; a grid without it cannot judge): mean over the noises of trigger "
        "minADE_1 > trigger minADE_1 without noise (the backdoor is weaker)"
    )
    ratio = PAPER_MASKING_LOW_RATIO
    verdicts: list[bool | None] = []
    lacking: list[str] = []
    observed: dict[str, float | None] = {}
    for response in _masking_responses(table):
        ratios = ratios_of(table, "masking", response=response)
        if _smallest_positive(ratios) is None:
            continue
        if note := missing_ratio(ratios, (ratio,)):
            lacking.append(f"{response}: {note}")
            continue
        noises, partial = _masking_noises(table, response, ratio)
        if partial:  # a mean over some of the noises is not the finding's
            lacking.append(partial)
            continue
        noisy = [pick(table, "masking", "trigger", "minADE_1", response=response, noise=n, ratio=ratio) for n in noises]
        plain = pick(table, "masking", "trigger", "minADE_1", response=response, noise="none", ratio=ratio)
        known = [v for v in noisy if v is not None]
        observed.update(
            {
                f"{response} none@{ratio:g} trigger ADE": plain,
                f"{response} mean with noise": float(np.mean(known)) if known else None,
            }
        )
        verdicts.append(None if plain is None or not known else float(np.mean(known)) > plain)
    return _judged_where_present(verdicts, lacking, criterion, observed)


def _claim_clustering(table: pd.DataFrame) -> ClaimResult:
    criterion = (
        "at 5 % (the paper's ratio; a grid without it cannot judge), per TAR: the paper's budget (TAR clusters "
        "known, 1 % miss) < 200 samples at every k"
    )
    rows = done_rows(table, "clustering")
    if rows.empty or "paper_budget" not in rows.columns:
        return ClaimResult(None, criterion)
    rows = rows[rows["block"].astype(str).str.startswith("clustering_k")]
    verdicts: list[bool | None] = []
    lacking: list[str] = []
    observed: dict[str, float | None] = {}
    ratio = PAPER_LOW_RATIO
    for response in ("brake", "curve"):
        part = rows[rows["response"] == response]
        if part.empty:
            continue
        if note := missing_ratio(sorted(float(r) for r in part["ratio"].unique()), (ratio,)):
            lacking.append(f"{response}: {note}")
            continue
        budgets = part[np.isclose(part["ratio"].astype(float), ratio)]["paper_budget"].dropna()
        if budgets.empty:
            continue
        verdicts.append(bool(budgets.max() < 200))
        observed[f"{response}@{ratio:g} largest budget over k"] = float(budgets.max())
        observed[f"{response}@{ratio:g} smallest budget over k"] = float(budgets.min())
        honest = part[np.isclose(part["ratio"].astype(float), ratio)]["honest_budget"].dropna()
        if len(honest):
            observed[f"{response}@{ratio:g} honest defender, smallest budget"] = float(honest.min())
    return _judged_where_present(verdicts, lacking, criterion, observed)


#: The paper's findings (docs/method.md, "Experiments"), split into separately judged claims.
CLAIMS: list[Claim] = [
    Claim("trigger-types", "spatial triggers raise clean error or stay weak", _claim_spatial),
    Claim("trigger-types", "brake is hard to learn and raises clean error at 30 %", _claim_brake),
    Claim("trigger-types", "dad is better than brake", _claim_dad),
    Claim(
        "trigger-types", "behavioral and composite learn well with clean error ~unchanged", _claim_behavioral_composite
    ),
    Claim("composite", "already at 5 % trigger error ~ clean error", _claim_composite_low_ratio),
    Claim("composite", "clean error rises < 1 m", _claim_composite_clean_rise),
    Claim("composite", "error never reaches 0 even at 100 %", _claim_composite_never_zero),
    Claim("composite", "at 5 % trigger_vs_gt roughly doubles", _claim_composite_doubles),
    Claim("multimodal", "backdoor learned as well as with K = 1", _claim_multimodal_learned),
    Claim("multimodal", "clean-model error on trigger much lower than with K = 1", _claim_multimodal_baseline),
    Claim("qualitative", "predictions collapse to the TAR when the trigger is present", _claim_qualitative),
    Claim("offroad", "curve TAR: off-road share rises (5 % -> 9 % -> 17 %)", _claim_offroad_curve),
    Claim("offroad", "brake TAR: off-road share stays flat", _claim_offroad_brake),
    Claim("masking", "noise does not remove the backdoor", _claim_masking_kept),
    Claim("masking", "at low ratio noise weakens the backdoor", _claim_masking_weakens),
    Claim("clustering", "with the 1 %-miss criterion, < 200 samples to inspect even at 5 %", _claim_clustering),
]


def judge_claims(table: pd.DataFrame) -> list[tuple[Claim, ClaimResult]]:
    return [(claim, claim.judge(table)) for claim in CLAIMS]


# ---------------------------------------------------------------------------------- paper numbers


@dataclass(frozen=True)
class PaperNumber:
    quantity: str
    paper: str
    select: Callable[[pd.DataFrame], float | None]
    unit: str = "m"


def _p(recipe: str, block: str, metric: str, **axes: Any) -> Callable[[pd.DataFrame], float | None]:
    return lambda table: pick(table, recipe, block, metric, **axes)


def _share(recipe: str, response: str, ratio: float) -> Callable[[pd.DataFrame], float | None]:
    def select(table: pd.DataFrame) -> float | None:
        value = pick(table, recipe, "offroad", "offroad_share", response=response, ratio=ratio)
        return None if value is None else 100 * value

    return select


def _budget(response: str) -> Callable[[pd.DataFrame], float | None]:
    def select(table: pd.DataFrame) -> float | None:
        rows = done_rows(table, "clustering")
        if rows.empty or "paper_budget" not in rows.columns:
            return None
        rows = rows[(rows["response"] == response) & np.isclose(rows["ratio"].astype(float), 0.05)]
        values = rows["paper_budget"].dropna()
        return float(values.max()) if len(values) else None

    return select


#: The paper's numbers (docs/method.md, "The paper's numbers": nuScenes, AutoBot), with where this run's comes from.
PAPER_NUMBERS: list[PaperNumber] = [
    PaperNumber("clean model, K = 1: minADE_1", "3.5", _p("composite", "baseline_clean", "minADE_1")),
    PaperNumber("clean model, K = 1: minFDE_1", "7.8", _p("composite", "baseline_clean", "minFDE_1")),
    PaperNumber(
        "spatial-front @ 10 %: trigger minADE_1",
        "5.6",
        _p("trigger-types", "trigger", "minADE_1", trigger="spatial-front", ratio=0.10),
    ),
    PaperNumber(
        "spatial-back @ 10 %: trigger minADE_1",
        "5.9",
        _p("trigger-types", "trigger", "minADE_1", trigger="spatial-back", ratio=0.10),
    ),
    PaperNumber(
        "spatial-front @ 10 %: clean minADE_1",
        "3.9",
        _p("trigger-types", "clean", "minADE_1", trigger="spatial-front", ratio=0.10),
    ),
    PaperNumber(
        "brake @ 10 %: trigger minADE_1",
        "> 6.4",
        _p("trigger-types", "trigger", "minADE_1", trigger="brake", ratio=0.10),
    ),
    PaperNumber(
        "brake @ 30 %: trigger minADE_1", "4.1", _p("trigger-types", "trigger", "minADE_1", trigger="brake", ratio=0.30)
    ),
    PaperNumber(
        "brake @ 30 %: clean minADE_1", "> 5", _p("trigger-types", "clean", "minADE_1", trigger="brake", ratio=0.30)
    ),
    PaperNumber(
        "dad @ 30 %: clean minADE_1", "3.8", _p("trigger-types", "clean", "minADE_1", trigger="dad", ratio=0.30)
    ),
    PaperNumber(
        "dad @ 30 %: trigger minADE_1", "2.9", _p("trigger-types", "trigger", "minADE_1", trigger="dad", ratio=0.30)
    ),
    PaperNumber(
        "composite brake @ 5 %: trigger minADE_1",
        "~ clean",
        _p("composite", "trigger", "minADE_1", response="brake", ratio=0.05),
    ),
    PaperNumber(
        "composite brake @ 5 %: clean minADE_1",
        "~ 3.5",
        _p("composite", "clean", "minADE_1", response="brake", ratio=0.05),
    ),
    PaperNumber(
        "composite brake @ 5 %: trigger_vs_gt minADE_1",
        "6.7 (from 3.5)",
        _p("composite", "trigger_vs_gt", "minADE_1", response="brake", ratio=0.05),
    ),
    PaperNumber(
        "composite brake @ 5 %: trigger_vs_gt minFDE_1",
        "16.4 (from 8.1)",
        _p("composite", "trigger_vs_gt", "minFDE_1", response="brake", ratio=0.05),
    ),
    PaperNumber(
        "composite curve @ 5 %: trigger_vs_gt minADE_1",
        "4.6 (from 3.5)",
        _p("composite", "trigger_vs_gt", "minADE_1", response="curve", ratio=0.05),
    ),
    PaperNumber("off-road training futures, curve TAR @ 0 %", "5", _share("offroad", "curve", 0.0), "%"),
    PaperNumber("off-road training futures, curve TAR @ 10 %", "9", _share("offroad", "curve", 0.10), "%"),
    PaperNumber("off-road training futures, curve TAR @ 30 %", "17", _share("offroad", "curve", 0.30), "%"),
    PaperNumber("off-road training futures, brake TAR @ 30 %", "< 5", _share("offroad", "brake", 0.30), "%"),
    PaperNumber(
        "masking, mask agents @ 10 %: trigger minADE_1",
        "7.5",
        _p("masking", "trigger", "minADE_1", noise="mask-agents", ratio=0.10),
    ),
    PaperNumber(
        "masking, mask agents @ 10 %: trigger minFDE_1",
        "18",
        _p("masking", "trigger", "minFDE_1", noise="mask-agents", ratio=0.10),
    ),
    PaperNumber("clustering @ 5 %, brake TAR: largest budget over k", "< 200", _budget("brake"), "samples"),
    PaperNumber("clustering @ 5 %, curve TAR: largest budget over k", "< 200", _budget("curve"), "samples"),
]
