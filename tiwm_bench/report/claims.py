"""The significance table and the paper's three claims: paired scenario-bootstrap intervals of the ADE
difference between planners (`significance_tables`), from the per-sample files (`tiwm_bench.report.samples`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Final, Literal, TypeAlias

import numpy as np

from tiwm_bench.core.labels import TOP1_MAX_PROTOCOL
from tiwm_bench.report.aggregate import as_json
from tiwm_bench.report.records import PlannerRecord, planner_groups, seeds_of
from tiwm_bench.report.samples import PlannerSamples, load_group_samples
from tiwm_bench.report.significance import (
    DEFAULT_CONFIDENCE,
    DEFAULT_NUM_RESAMPLES,
    DEFAULT_SEED,
    Verdict,
    paired_bootstrap,
)

#: The side of 0 a claim expects the ADE difference's interval on.
Expected: TypeAlias = Literal["lower", "higher"]
#: Whether a pair could be tested: both planners scored with per-sample files on the same samples, one
#: of them not scored here ("not run"), or their per-sample files missing or not comparable ("not tested").
PairStatus: TypeAlias = Literal["tested", "not run", "not tested"]
#: A claim's (or one of its pairs') answer: the interval on the claimed side, on the other, containing 0,
#: the pairs disagreeing, or a pair's status.
ClaimAnswer: TypeAlias = Literal["yes", "no", "not significant", "mixed", "not run", "not tested"]


@dataclass(frozen=True)
class ClaimPair:
    """One paired test a claim reads: ADE(planner) - ADE(reference), expected on the `expected` side of 0."""

    planner: str
    reference: str
    expected: Expected


@dataclass(frozen=True)
class PaperClaim:
    """One of the paper's principles as paired tests.

    Attributes:
        id: its number in the abstract.
        claim: a short name.
        paper: the paper's words.
        test: how it is tested, in words.
        pairs: the pairs it reads.
    """

    id: int
    claim: str
    paper: str
    test: str
    pairs: tuple[ClaimPair, ...]


#: The planners every TIWM variant is compared with in the significance table.
SIGNIFICANCE_REFERENCES: Final[tuple[str, ...]] = ("future-no-intent", "constant-velocity")
#: The paper's three principles (abstract) as paired tests.
PAPER_CLAIMS: Final[tuple[PaperClaim, ...]] = (
    PaperClaim(
        1, "Current tokens alone are strong",
        "(1) sparse intent tokens alone achieve 0.487 m ADE, demonstrating strong performance without future "
        "prediction",
        "current-no-intent (the decoder reads the current tokens T_t only, no intent loss) has a lower mean ADE "
        "than constant velocity on the same samples: yes if the 95 % interval of ADE(current-no-intent) - "
        "ADE(constant-velocity) lies below 0, no if it lies above 0, not significant if it contains 0.",
        (ClaimPair("current-no-intent", "constant-velocity", "lower"),)),
    PaperClaim(
        2, "Future-conditioned decoding helps",
        "(2) conditioning trajectory decoding on predicted future tokens reduces ADE to 0.382 m, a 21.6% "
        "improvement",
        "future-no-intent (the decoder also reads the predicted future tokens I_{t+1}) has a lower mean ADE than "
        "current-no-intent: yes if the 95 % interval of ADE(future-no-intent) - ADE(current-no-intent) lies below "
        "0, no if above 0, not significant if it contains 0.",
        (ClaimPair("future-no-intent", "current-no-intent", "lower"),)),
    PaperClaim(
        3, "The intent loss hurts",
        "(3) explicit reconstruction loss degrades performance",
        "adding the intent loss (λ = 100) raises the mean ADE, with future tokens and with current tokens: "
        "ADE(future-intent) - ADE(future-no-intent) > 0 and ADE(current-intent) - ADE(current-no-intent) > 0. "
        "Each pair is answered like the claims above; the claim is yes only if both intervals lie above 0, no if "
        "both lie below, not significant if both contain 0, and mixed otherwise.",
        (ClaimPair("future-intent", "future-no-intent", "higher"),
         ClaimPair("current-intent", "current-no-intent", "higher"))),
)

_SIGNIFICANCE_NOTES: Final[tuple[str, ...]] = (
    "Δ ADE = mean over the same validation samples of ADE(planner) - ADE(reference); ADE is Table I's "
    f"({TOP1_MAX_PROTOCOL}). Negative: the planner is better.",
    f"95 % interval: percentile interval of a paired bootstrap that resamples whole scenarios with replacement "
    f"(samples of one scenario are correlated), {DEFAULT_NUM_RESAMPLES} resamples, numpy seed {DEFAULT_SEED}; "
    "each scenario weighs its number of samples, as the mean over samples does (tiwm_bench.report.significance).",
    "Several seeds: each sample's ADE is averaged over the planner's seeds first; the interval then shows the "
    "scenario-to-scenario variation of the seed-averaged model, not the spread between seeds (Table I's ± "
    "across seeds).",
    "lower / higher: the interval lies below / above 0; not significant: it contains 0. Each interval is 95 % "
    "on its own (no correction for the number of comparisons).",
    "not run: a planner has no eval.json here; not tested: a per-sample file (eval-samples.parquet) is missing "
    "or stale, or the two planners were scored on different samples.",
)
_CLAIM_NOTE: Final[str] = (
    "yes / no: the interval lies on the claimed / the opposite side of 0; not significant: it contains 0; "
    "not run: a planner the claim needs has no eval.json here; not tested: its per-sample files are missing.")


@dataclass(frozen=True)
class PairRow:
    """ADE(planner) - ADE(reference) on their common samples, with its interval (metres).

    Attributes:
        planner, reference: the two planners; seeds, reference_seeds: their runs' training seeds.
        status: whether the pair was tested; reason: why not (None when tested).
        mean_difference_m, ci_low_m, ci_high_m: the mean difference and its interval (None unless tested).
        confidence, num_resamples, seed: the bootstrap's settings.
        num_samples, num_scenarios: the paired samples and the resampled scenarios (None unless tested).
        verdict: where the interval lies (None unless tested).
    """

    planner: str
    reference: str
    seeds: tuple[int, ...]
    reference_seeds: tuple[int, ...]
    status: PairStatus
    reason: str | None
    mean_difference_m: float | None
    ci_low_m: float | None
    ci_high_m: float | None
    confidence: float
    num_resamples: int
    seed: int
    num_samples: int | None
    num_scenarios: int | None
    verdict: Verdict | None


@dataclass(frozen=True)
class ClaimPart(PairRow):
    """A pair a claim reads: the `PairRow`, the side of 0 the claim expects and its answer."""

    expected: Expected
    answer: ClaimAnswer


class _PairedTests:
    """Paired bootstraps between the planners of `records`, each planner's samples loaded once."""

    def __init__(self, records: Sequence[PlannerRecord], num_resamples: int, seed: int, root: Path | None,
                 samples: Mapping[str, PlannerSamples | str] | None = None) -> None:
        self.groups = {g[0].planner: g for g in planner_groups(records)}
        self.num_resamples, self.seed, self.root = num_resamples, seed, root
        self._samples: dict[str, PlannerSamples | str] = {} if samples is None else dict(samples)

    def samples(self, planner: str) -> PlannerSamples | str:
        if planner not in self._samples:
            self._samples[planner] = load_group_samples(self.groups[planner], self.root)
        return self._samples[planner]

    def pair(self, planner: str, reference: str) -> PairRow:
        """ADE(planner) - ADE(reference) on their common samples: status "tested", "not run" or "not tested"."""
        row = PairRow(
            planner=planner, reference=reference,
            seeds=seeds_of(self.groups.get(planner, [])),
            reference_seeds=seeds_of(self.groups.get(reference, [])),
            status="tested", reason=None, mean_difference_m=None, ci_low_m=None, ci_high_m=None,
            confidence=DEFAULT_CONFIDENCE, num_resamples=self.num_resamples, seed=self.seed,
            num_samples=None, num_scenarios=None, verdict=None)
        missing = [name for name in (planner, reference) if name not in self.groups]
        if missing:
            return replace(row, status="not run", reason=f"{' and '.join(missing)} not run")
        a, b = self.samples(planner), self.samples(reference)
        if isinstance(a, str):
            return replace(row, status="not tested", reason=a)
        if isinstance(b, str):
            return replace(row, status="not tested", reason=b)
        reason = None
        if a.dataset_hashes != b.dataset_hashes:
            reason = f"{planner} and {reference} were scored on different datasets"
        elif not (np.array_equal(a.scenario_ids, b.scenario_ids) and np.array_equal(a.anchor_frames, b.anchor_frames)):
            reason = (f"{planner} and {reference} were scored on different samples "
                      f"({a.ade_m.size} and {b.ade_m.size})")
        if reason is not None:
            return replace(row, status="not tested", reason=reason)
        result = paired_bootstrap(a.ade_m, b.ade_m, a.scenario_ids, num_resamples=self.num_resamples,
                                  seed=self.seed)
        return replace(row, mean_difference_m=result.mean_difference, ci_low_m=result.ci_low,
                       ci_high_m=result.ci_high, confidence=result.confidence, num_samples=result.num_samples,
                       num_scenarios=result.num_scenarios, verdict=result.verdict())


def _answer(pair: PairRow, expected: Expected) -> ClaimAnswer:
    """yes: the interval lies on the `expected` side of 0 ("lower" or "higher"); no: on the other side."""
    if pair.status != "tested":
        return pair.status
    return "not significant" if pair.verdict == "not significant" else "yes" if pair.verdict == expected else "no"


def _claim_answer(answers: Sequence[ClaimAnswer]) -> ClaimAnswer:
    if len(answers) == 1:
        return answers[0]
    for missing in ("not run", "not tested"):
        if missing in answers:
            return missing
    return answers[0] if len(set(answers)) == 1 else "mixed"


@dataclass(frozen=True)
class ClaimRow:
    """A paper claim answered: the claim's `PaperClaim` fields but its pairs, the `parts` it read and the
    `answer` ("yes" only if every part is, and so on: see `PAPER_CLAIMS`)."""

    id: int
    claim: str
    paper: str
    test: str
    parts: tuple[ClaimPart, ...]
    answer: ClaimAnswer


@dataclass(frozen=True)
class SignificanceTable:
    """Every TIWM variant against each of `references`, one `PairRow` per pair."""

    caption: str
    notes: tuple[str, ...]
    references: tuple[str, ...]
    rows: tuple[PairRow, ...]


@dataclass(frozen=True)
class ClaimsTable:
    """The paper's claims, one `ClaimRow` each."""

    caption: str
    notes: tuple[str, ...]
    rows: tuple[ClaimRow, ...]


@dataclass(frozen=True)
class SignificanceTables:
    """The significance table and the claims answered from the same tests."""

    significance: SignificanceTable
    claims: ClaimsTable

    def to_dict(self) -> dict[str, Any]:
        """{"significance": ..., "claims": ...}, JSON-ready."""
        return as_json(self)


def _claim_part(tests: _PairedTests, pair: ClaimPair) -> ClaimPart:
    row = tests.pair(pair.planner, pair.reference)
    return ClaimPart(**asdict(row), expected=pair.expected, answer=_answer(row, pair.expected))


def significance_tables(records: Sequence[PlannerRecord], num_resamples: int = DEFAULT_NUM_RESAMPLES,
                        seed: int = DEFAULT_SEED, root: str | Path | None = None,
                        samples: Mapping[str, PlannerSamples | str] | None = None) -> SignificanceTables:
    """The significance table and the paper's claims, from the per-sample files beside each eval.json.

        tests = significance_tables(records, root=root)
        tests.significance.rows   # each TIWM variant against SIGNIFICANCE_REFERENCES
        tests.claims.rows         # PAPER_CLAIMS, each answered yes / no / not significant / ...

    A significance row compares one TIWM variant (any kind "tiwm" planner) with a reference
    (`SIGNIFICANCE_REFERENCES`). `root` (optional): paths in the reasons are shown relative to it.
    `samples`: `load_samples(records, root)` when the caller has it already; None reads each
    planner's files when a test first needs them.
    """
    tests = _PairedTests(records, num_resamples, seed, None if root is None else Path(root), samples)
    rows = [tests.pair(group[0].planner, reference) for group in planner_groups(records) if group[0].kind == "tiwm"
            for reference in SIGNIFICANCE_REFERENCES if reference != group[0].planner]
    claims = []
    for claim in PAPER_CLAIMS:
        parts = tuple(_claim_part(tests, pair) for pair in claim.pairs)
        claims.append(ClaimRow(id=claim.id, claim=claim.claim, paper=claim.paper, test=claim.test, parts=parts,
                               answer=_claim_answer([part.answer for part in parts])))
    return SignificanceTables(
        significance=SignificanceTable(
            caption="Significance: ADE difference of every TIWM variant to "
                    + " and to ".join(f"`{r}`" for r in SIGNIFICANCE_REFERENCES) + ".",
            notes=_SIGNIFICANCE_NOTES, references=SIGNIFICANCE_REFERENCES, rows=tuple(rows)),
        claims=ClaimsTable(caption="Claims of the paper, answered from the 95 % intervals above.",
                           notes=(_CLAIM_NOTE,), rows=tuple(claims)),
    )
