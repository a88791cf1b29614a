"""The paper's findings, tested on the study's table rows, whatever comes out.

Each finding is one difference of transfer rates (or one rate) on the training seeds both rows have, with the
paper's value beside ours and two 95% intervals: over training seeds (a t-interval of the per-seed
differences, paired by training seed; needs two seeds) and over episodes (Newcombe's interval of the
difference of the pooled rates; the rows share their evaluation seeds, and outcomes on a shared seed tend to
agree, so treating them as independent widens it). The verdict rules are fixed here, before any data, and use
the seed interval when there is one (the paper's claims are about training seeds), else the episode interval:

- ``holds``: the interval lies on the finding's side of its threshold;
- ``contradicted``: it lies wholly on the other side;
- ``not shown``: it straddles the threshold;
- ``not testable``: a row is missing, or the finding presupposes another that is not shown.
"""

from __future__ import annotations

from dataclasses import dataclass

from causal_act.evaluation.stats import newcombe_difference, t_interval, wilson_interval

ACT, CAUSAL, RANDOM, FULL = "ACT", "Causal-ACT", "Causal-ACT (random graph)", "Causal-ACT (full graph)"
DR_ROWS = ("ACT + DR (k=inf)", "ACT + DR (k=6)", "ACT + DR (k=3)", "ACT + DR (k=0)")  # K falling
BEST_DR = "ACT + DR (k=0)"  # the paper's best DR row
METRIC = "transfer"
# "Close to the best DR": Causal-ACT at most this far below it (the paper's gap is 0.82 vs 0.91 = 0.09).
CLOSE_MARGIN = 0.15
# "Near zero": the full graph's transfer rate at most this (the paper's is 0.02).
NEAR_ZERO = 0.10
# "Most of the drop": the fraction of ACT's drop that Causal-ACT closes (the paper's: 0.59 of 0.66).
MOST = 0.5


@dataclass(frozen=True)
class Term:
    """One side of a difference: a table row's transfer rate in a split."""

    method: str
    split: str = "ood"


def _cell(rows: dict[str, dict], term: Term) -> dict | None:
    return ((rows.get(term.method) or {}).get(f"{term.split}_intervals") or {}).get(METRIC)


def _paper(rows: dict[str, dict], term: Term) -> float | None:
    return ((rows.get(term.method) or {}).get("paper") or {}).get(term.split, {}).get(METRIC)


def difference(rows: dict[str, dict], a: Term, b: Term) -> dict:
    """a - b on the training seeds both rows have: the mean of the per-seed differences, their t-interval, and
    the episode interval of the pooled rates over those seeds. Only the paper's value (``ours`` None) when a row
    is missing or no seed is shared."""
    pa, pb = _paper(rows, a), _paper(rows, b)
    paper = None if pa is None or pb is None else round(pa - pb, 4)
    ca, cb = _cell(rows, a), _cell(rows, b)
    paired = [] if ca is None or cb is None else sorted(set(ca["per_seed"]) & set(cb["per_seed"]), key=int)
    if not paired:
        return {"kind": "difference", "ours": None, "paper": paper}
    per_seed = [ca["per_seed"][s] - cb["per_seed"][s] for s in paired]
    (ka, na), (kb, nb) = ([sum(c["per_seed_counts"][s][i] for s in paired) for i in (0, 1)] for c in (ca, cb))
    episode = newcombe_difference(ka, na, kb, nb)
    return {"kind": "difference", "ours": round(sum(per_seed) / len(per_seed), 4), "paper": paper,
            "paired_seeds": [int(s) for s in paired], "per_seed": [round(d, 4) for d in per_seed],
            "seed_t95": t_interval(per_seed, bounds=(-1.0, 1.0)),
            "episode95": [round(episode[0], 4), round(episode[1], 4)]}


def rate(rows: dict[str, dict], a: Term) -> dict:
    """a's pooled rate with its intervals; only the paper's value (``ours`` None) when the row is missing."""
    c = _cell(rows, a)
    if c is None:
        return {"kind": "rate", "ours": None, "paper": _paper(rows, a)}
    lo, hi = wilson_interval(c["successes"], c["episodes"])
    return {"kind": "rate", "ours": c["mean"], "paper": _paper(rows, a),
            "paired_seeds": sorted(int(s) for s in c["per_seed"]), "per_seed": list(c["per_seed"].values()),
            "seed_t95": c["seed_t95"], "episode95": [round(lo, 4), round(hi, 4)]}


def verdict(stat: dict, threshold: float, above: bool = True) -> str:
    """Where the stat's interval lies against ``threshold`` (``above``: the finding says greater); a stat without
    intervals (a row missing) is not testable."""
    if stat.get("episode95") is None:
        return "not testable"
    lo, hi = stat["seed_t95"] or stat["episode95"]
    if not above:
        lo, hi, threshold = -hi, -lo, -threshold
    if lo > threshold:
        return "holds"
    if hi < threshold:
        return "contradicted"
    return "not shown"


def judge_findings(table_rows: list[dict], causal: str = CAUSAL, random: str = RANDOM, full: str = FULL) -> list[dict]:
    """The paper's findings on rows from ``tables.build_rows`` (both splits), each with its verdict; ``causal``,
    ``random`` and ``full``: the rows that play Causal-ACT's (another configuration's, under the same rules)."""
    rows = {r["method"]: r for r in table_rows}
    findings = []

    def add(key: str, claim: str, test: str, stat: dict, result: str, note: str = "") -> dict:
        f = {"key": key, "claim": claim, "test": test, **stat, "verdict": result}
        if note:
            f["note"] = note
        findings.append(f)
        return f

    drop = difference(rows, Term(ACT, "id"), Term(ACT, "ood"))
    f1 = add("act_drop", "ACT's OOD transfer is well below its ID transfer",
             "ACT ID - ACT OOD > 0", drop, verdict(drop, 0.0))

    gain = difference(rows, Term(causal), Term(ACT))
    closes = "not testable" if f1["verdict"] != "holds" else verdict(gain, MOST * drop["ours"])
    add("causal_closes_drop", "Causal-ACT closes most of ACT's drop",
        f"{causal} OOD - ACT OOD > {MOST} x ACT's drop", gain, closes,
        "" if f1["verdict"] == "holds" else "ACT's drop is not shown, so there is no drop to close")

    # The best DR is the paper's (k=0), fixed in advance: picking ours by its OOD rate would select on `clean`.
    vs_dr = difference(rows, Term(causal), Term(BEST_DR))
    add("causal_near_best_dr", "Causal-ACT is close to the best DR",
        f"{causal} OOD - {BEST_DR} OOD > -{CLOSE_MARGIN}", vs_dr, verdict(vs_dr, -CLOSE_MARGIN))

    trend = difference(rows, Term(DR_ROWS[-1]), Term(DR_ROWS[0]))
    means = {m: _cell(rows, Term(m))["mean"] for m in DR_ROWS if _cell(rows, Term(m)) is not None}  # K falling
    ordered = list(means.values())
    monotone = all(x <= y for x, y in zip(ordered, ordered[1:]))
    add("dr_improves_as_k_falls", "DR improves as K falls",
        "DR k=0 OOD - DR k=inf OOD > 0", trend, verdict(trend, 0.0),
        f"means as K falls ({', '.join(m.split('(')[1][:-1] for m in means)}): "
        + ", ".join(f"{v:.3f}" for v in ordered) + (" (non-decreasing)" if monotone else " (not monotone)")
        if means else "no DR row")

    searched = difference(rows, Term(causal), Term(random))
    add("searched_above_random", "The searched graph beats random graphs",
        f"{causal} OOD - {random} OOD > 0", searched, verdict(searched, 0.0))

    full_rate = rate(rows, Term(full))
    vs_full = difference(rows, Term(causal), Term(full))
    add("full_graph_near_zero", "The full graph is near zero",
        f"full-graph OOD transfer < {NEAR_ZERO}", full_rate, verdict(full_rate, NEAR_ZERO, above=False),
        "" if vs_full["ours"] is None else f"searched minus full: {vs_full['ours']:+.3f} "
        f"(episode 95% [{vs_full['episode95'][0]:+.3f}, {vs_full['episode95'][1]:+.3f}])")
    return findings


def findings_markdown(findings: list[dict], preset: str, rows: str = "") -> str:
    """The findings' table; ``rows``: which rows played Causal-ACT's, when they are another configuration's."""
    title = f"### The paper's findings, tested ({preset} preset, OOD = `clean`, transfer rate)"
    lines = [title, ""] + ([f"Rows: {rows}.", ""] if rows else []) + [
             "| finding | test | paper | ours | seeds | seed 95% | episode 95% | verdict |",
             "|---|---|---|---|---|---|---|---|"]

    for f in findings:
        sign = "+" if f.get("kind") == "difference" else ""  # differences carry their sign, rates do not

        def iv(v: list[float] | None) -> str:
            return "n/a" if v is None else f"[{v[0]:{sign}.2f}, {v[1]:{sign}.2f}]"

        ours = "missing" if f["ours"] is None else f"{f['ours']:{sign}.3f}"
        paper = "" if f.get("paper") is None else f"{f['paper']:{sign}.2f}"
        seeds = " ".join(map(str, f.get("paired_seeds", []))) or "-"
        lines.append(f"| {f['claim']} | {f['test']} | {paper} | {ours} | {seeds} | {iv(f.get('seed_t95'))} | "
                     f"{iv(f.get('episode95'))} | **{f['verdict']}** |")
    lines += [""] + [f"- {f['claim']}: {f['note']}." for f in findings if f.get("note")]
    lines += ["", "Verdicts use the seed interval when two or more training seeds are paired, else the episode "
              "interval; rules in `causal_act/study/findings.py`."]
    return "\n".join(lines) + "\n"
