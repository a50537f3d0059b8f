"""Tables and figures of a sweep, ours beside the paper's (always labelled as the paper's).

``write_report(records, out)`` writes ``tables.md``, ``mae_per_shift.png`` and one
``qualitative_<protocol>_<shift>.png`` per saved panel, each atomically; it only reads the
cell records and the saved qualitative arrays, so it can be rerun on any finished sweep, and
it merges the result files of a sharded one (``--shard``): ``python -m experiments.report
results/default``.
"""

from __future__ import annotations

import csv
import io as _io
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Sequence, Tuple

import numpy as np
from matplotlib.figure import Figure

from experiments.configs import COLUMNS, ONLINE_SHIFTS, VARIANTS
from experiments.stats import (Interval, paired_bootstrap, percentile_interval, resample_counts, resampled_means,
                               room_means, room_weights)
from pcal_jax import io
from pcal_jax.methods import METHODS
from pcal_jax.shifts import SHIFTS
from pcal_jax.metrics import METRIC_NAMES

PAPER_CSV = Path(__file__).resolve().parent / "paper" / "depth_tables.csv"
HIGHER_IS_BETTER = {"delta1", "delta2", "delta3"}
PAPER_LABEL = "paper (real data: Stanford 2D-3D-S + OmniScenes, aggregated)"


def load_paper_rows(dataset: str = "aggregated") -> Dict[tuple, Dict[str, dict]]:
    """The paper's rows keyed by (protocol, shift) -> method_id -> {table, metrics...}."""
    table: Dict[tuple, Dict[str, dict]] = defaultdict(dict)
    with open(PAPER_CSV, newline="") as f:
        for row in csv.DictReader(f):
            if row["dataset"] != dataset:
                continue
            shift = row["shift"] or "dataset_shift"  # the offline tables use the target set as is
            table[(row["protocol"], shift)][row["method_id"]] = {
                "table": row["table"], **{m: float(row[m]) for m in METRIC_NAMES}
            }
    return table


def _by_setting(records: Iterable[Mapping]) -> Dict[tuple, Dict[str, List[Mapping]]]:
    """The records grouped ``{(protocol, shift): {method: [record per seed, ...]}}``."""
    groups: Dict[tuple, Dict[str, List[Mapping]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        groups[(r["protocol"], r["shift"])][r["method"]].append(r)
    return groups


def _mean_over_seeds(records: Iterable[Mapping]) -> Dict[tuple, Dict[str, dict]]:
    out: Dict[tuple, Dict[str, dict]] = {}
    for key, methods in _by_setting(records).items():
        out[key] = {
            m: {**{n: float(np.mean([r[n] for r in rs])) for n in METRIC_NAMES},
                "seeds": len(rs), "num_images": rs[0]["num_images"]}
            for m, rs in methods.items()
        }
    return out


def _best(rows: Mapping[str, Mapping[str, float]], metric: str, exclude: Sequence[str]) -> float | None:
    values = [r[metric] for m, r in rows.items() if m not in exclude]
    if not values:
        return None
    return max(values) if metric in HIGHER_IS_BETTER else min(values)


def _markdown_table(rows: Mapping[str, Mapping[str, float]], labels: Mapping[str, str], oracle: Sequence[str],
                    extra: Mapping[str, str] | None = None, extra_header: str = "") -> str:
    """One table: a row per method, the metrics, and optionally one ``extra`` column per method."""
    header = "| method | " + " | ".join(METRIC_NAMES) + " |" + (f" {extra_header} |" if extra is not None else "")
    lines = [header, "|" + "---|" * (len(METRIC_NAMES) + 1 + (extra is not None))]
    best = {m: _best(rows, m, oracle) for m in METRIC_NAMES}
    for method, row in rows.items():
        cells = []
        for metric in METRIC_NAMES:
            text = f"{row[metric]:.4f}"
            if method not in oracle and best[metric] is not None and np.isclose(row[metric], best[metric]):
                text = f"**{text}**"
            cells.append(text)
        if extra is not None:
            cells.append(extra.get(method, "–"))
        name = labels.get(method, method) + (" (oracle)" if method in oracle else "")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _interval_text(interval: Interval) -> str:
    return f"{interval.mean:+.4f} [{interval.low:+.4f}, {interval.high:+.4f}]" + (" †" if interval.significant else "")


def _competitors(methods: Iterable[str]) -> List[str]:
    """The methods ours is ranked against: every non-oracle one but ours and ours' variants."""
    return [m for m in methods if m != "ours" and m not in VARIANTS and not (m in METHODS and METHODS[m].oracle)]


LABELS = {**{m: METHODS[m].label for m in METHODS}, **{v: VARIANTS[v].label for v in VARIANTS}}


def comparisons(records: Sequence[Mapping]) -> Dict[tuple, dict]:
    """Per (protocol, shift): each method's MAE difference to no_adaptation, and ours' to the best
    other non-oracle method, as paired-bootstrap ``Interval``s over rooms (seeds averaged per room).

    Returns ``{key: {"vs_none": {method: Interval}, "ours_vs_best": (method, Interval) | None}}``;
    settings whose records carry no per-room values get empty entries.
    """
    groups = _by_setting(records)
    means = _mean_over_seeds(records)
    out: Dict[tuple, dict] = {}
    for key, by_method in groups.items():
        rooms = {m: room_means(rs) for m, rs in by_method.items()}

        def interval(a: str, b: str) -> Interval | None:
            common = sorted(set(rooms[a]) & set(rooms[b]))
            if not common:
                return None
            return paired_bootstrap([rooms[a][r] for r in common], [rooms[b][r] for r in common])

        vs_none = {}
        if "no_adaptation" in rooms:
            for m in by_method:
                if m != "no_adaptation" and (found := interval(m, "no_adaptation")) is not None:
                    vs_none[m] = found
        others = _competitors(by_method)
        ours_vs_best = None
        if "ours" in rooms and others:
            best = min(others, key=lambda m: means[key][m]["MAE"])
            found = interval("ours", best)
            ours_vs_best = None if found is None else (best, found)
        out[key] = {"vs_none": vs_none, "ours_vs_best": ours_vs_best}
    return out


def significance_counts(records: Sequence[Mapping]) -> Dict[str, tuple]:
    """``{"ours_beats_none": (measured, significant, settings), "ours_best": (...)}`` over every setting."""
    means, compared = _mean_over_seeds(records), comparisons(records)
    beats = best = settings = 0
    beats_sig = best_sig = 0
    for key, rows in means.items():
        if "ours" not in rows or "no_adaptation" not in rows:
            continue
        settings += 1
        beats += rows["ours"]["MAE"] < rows["no_adaptation"]["MAE"]
        vs = compared[key]["vs_none"].get("ours")
        beats_sig += bool(vs is not None and vs.significant and vs.mean < 0)
        others = _competitors(rows)
        best += all(rows["ours"]["MAE"] < rows[m]["MAE"] for m in others)
        pair = compared[key]["ours_vs_best"]
        best_sig += bool(pair is not None and pair[1].significant and pair[1].mean < 0)
    if not any(c["vs_none"] for c in compared.values()):  # an older sweep: no per-room values
        beats_sig = best_sig = None
    return {"ours_beats_none": (beats, beats_sig, settings), "ours_best": (best, best_sig, settings)}


def _ordered(rows: Mapping[str, dict], order: Sequence[str]) -> Dict[str, dict]:
    return {m: rows[m] for m in order if m in rows}


# The paper's data set names (depth_tables.csv) of our target domains (pcal_jax.data.domains).
PAPER_DATASETS = {"aggregated": "aggregated", "stanford": "Stanford2D3D", "omniscenes": "OmniScenes"}
_PAPER_LABELS = {
    "aggregated": PAPER_LABEL,
    "stanford": "paper (real data: Stanford 2D-3D-S)",
    "omniscenes": "paper (real data: OmniScenes, turtlebot)",
}


def dataset_names(records: Sequence[Mapping]) -> List[str]:
    """The target data sets the records break down by (``per_dataset``): the paper's two in its
    order, then any other by name (so merged shards give the same tables as one run)."""
    names = {name for r in records for name in (r.get("per_dataset") or {})}
    known = [n for n in PAPER_DATASETS if n in names]  # the paper's order; never the records' order
    return known + sorted(names - set(known))


def dataset_records(records: Sequence[Mapping], name: str) -> List[dict]:
    """The records restricted to one target data set: its metrics, images and rooms only."""
    out = []
    for r in records:
        part = (r.get("per_dataset") or {}).get(name)
        if part is None:
            continue
        rooms = set(part["rooms"])
        out.append({**r, **{m: part[m] for m in METRIC_NAMES}, "num_images": part["num_images"],
                    "scene_mae": {k: v for k, v in (r.get("scene_mae") or {}).items() if k in rooms},
                    **({"scene_images": {k: v for k, v in r["scene_images"].items() if k in rooms}}
                       if "scene_images" in r else {})})
    return out


def _kendall_tau(a: Sequence[float], b: Sequence[float]) -> float:
    """Kendall's τ-b of two equally long score lists (ties counted as neither)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    i, j = np.triu_indices(len(a), k=1)
    da, db = np.sign(a[i] - a[j]), np.sign(b[i] - b[j])
    n0 = len(i)
    ta, tb = np.sum(da == 0), np.sum(db == 0)
    denominator = np.sqrt((n0 - ta) * (n0 - tb))
    return float(np.sum(da * db) / denominator) if denominator > 0 else float("nan")


def _spearman_rho(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's ρ (Pearson's r of average ranks)."""

    def ranks(x):
        x = np.asarray(x, np.float64)
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x), dtype=np.float64)
        for value in np.unique(x):  # average the ranks of ties
            r[x == value] = r[x == value].mean()
        return r

    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denominator = np.sqrt(np.sum(ra**2) * np.sum(rb**2))
    return float(np.sum(ra * rb) / denominator) if denominator > 0 else float("nan")


def _agreement(maes: Mapping[tuple, Mapping[str, float]], paper: Mapping) -> Tuple[Dict[tuple, float], float]:
    """(τ per setting, ρ) of per-setting method MAEs ``{(protocol, shift): {method: MAE}}`` against
    the paper's rows: τ between the methods' MAEs in each setting with ≥ 3 methods in both; ρ
    between ours' relative MAE change vs no adaptation here and there, across settings (≥ 3)."""
    taus, here, there = {}, [], []
    for key, rows in maes.items():
        theirs = paper.get(key)
        if not theirs:
            continue
        common = [m for m in rows if m in theirs]
        if len(common) >= 3:
            taus[key] = _kendall_tau([rows[m] for m in common], [theirs[m]["MAE"] for m in common])
        if all(m in rows and m in theirs for m in ("ours", "no_adaptation")):
            here.append(rows["ours"] / rows["no_adaptation"] - 1)
            there.append(theirs["ours"]["MAE"] / theirs["no_adaptation"]["MAE"] - 1)
    return taus, (_spearman_rho(here, there) if len(here) >= 3 else float("nan"))


def _mean_tau(taus: Mapping[tuple, float]) -> float:
    """Mean of the settings' τ where defined (τ is undefined in a setting whose methods all tie); NaN if none."""
    defined = [v for v in taus.values() if np.isfinite(v)]
    return float(np.mean(defined)) if defined else float("nan")


def paper_agreement(records: Sequence[Mapping], dataset: str = "aggregated") -> dict | None:
    """How far our results follow the paper's on ``dataset``'s tables (issue 17's bar).

    Returns ``{"kendall_tau": mean over settings of τ between the methods' MAE here and in the
    paper, "settings": n, "per_setting": {key: τ}, "spearman_rho": ρ between ours' relative
    MAE change vs no adaptation here and in the paper across the settings, "beats_none": (here,
    paper, pairs) (``_beats_none``)}`` or None when no setting is in both.
    """
    ours = _mean_over_seeds(records)
    maes = {key: {m: row["MAE"] for m, row in rows.items()} for key, rows in ours.items()}
    paper = load_paper_rows(PAPER_DATASETS.get(dataset, dataset))
    taus, rho = _agreement(maes, paper)
    if not taus:
        return None
    return {"kendall_tau": _mean_tau(taus), "settings": len(taus), "per_setting": taus,
            "spearman_rho": rho, "beats_none": _beats_none(maes, paper)}


def _beats_none(maes: Mapping[tuple, Mapping[str, float]], paper: Mapping) -> Tuple[int, int, int]:
    """(here, in the paper, pairs): over the (setting, non-oracle method) pairs in both, how many
    methods have a lower MAE than no adaptation. Where τ is low, it says whether adaptation
    helping (or not) is what the rankings disagree on."""
    here = there = pairs = 0
    for key, rows in maes.items():
        theirs = paper.get(key) or {}
        if "no_adaptation" not in rows or "no_adaptation" not in theirs:
            continue
        for m in rows:
            if m == "no_adaptation" or m not in theirs or (m in METHODS and METHODS[m].oracle):
                continue
            pairs += 1
            here += rows[m] < rows["no_adaptation"]
            there += theirs[m]["MAE"] < theirs["no_adaptation"]["MAE"]
    return int(here), int(there), pairs


def agreement_intervals(records: Sequence[Mapping], dataset: str = "aggregated", *, level: float = 0.95,
                        num_resamples: int = 1000, seed: int = 0) -> dict | None:
    """The central ``level`` range of ``paper_agreement``'s τ and ρ over bootstrap resamples of the
    rooms: what other draws of as many rooms give, so how much of the bar's figures the rooms
    decide. It is the resamples' percentile range, not a confidence interval: a rank statistic's
    resamples need not centre on the sample's value (drawing a room twice changes the pooled MAEs'
    order), so the range can leave the point estimate out.

    Rooms are resampled with replacement within each target data set (each keeps its number of
    rooms, as the benchmark's design fixes it), the same draw for every method and for every
    setting on the same split (the target split's shifts and protocols share rooms:
    ``shifts.SHIFTS``), an independent draw per split. A resample's MAE of a method in a setting is the mean of its
    drawn rooms' MAEs (seeds averaged per room) weighted by their images (``scene_images``), so
    the draw of every room once is the pooled MAE ``paper_agreement`` ranks; records without
    image counts (older sweeps) weigh rooms equally (``"weighted_by": "rooms"``).

    Returns ``{"kendall_tau": (low, high), "spearman_rho": (low, high), "resamples": n,
    "weighted_by": "images" | "rooms"}``, or None without per-room values or paper settings.
    """
    paper = load_paper_rows(PAPER_DATASETS.get(dataset, dataset))
    groups = {key: by_method for key, by_method in _by_setting(records).items() if key in paper}
    values: Dict[tuple, Dict[str, dict]] = {}  # key -> method -> {room: MAE}
    weights: Dict[tuple, dict] = {}  # key -> {room: images}
    for key, by_method in groups.items():
        values[key] = {m: room_means(rs) for m, rs in by_method.items()}
        if any(not v for v in values[key].values()):
            return None  # an older sweep: no per-room values
        weights[key] = room_weights([r for rs in by_method.values() for r in rs])
    if not values:
        return None
    weighted = all(weights.values())
    by_split: Dict[str, List[tuple]] = defaultdict(list)
    for key in values:
        by_split[SHIFTS[key[1]].split if key[1] in SHIFTS else key[1]].append(key)
    # Each target data set keeps its number of rooms in every resample (the design fixes the mix).
    stratum = {room: name for r in records for name, part in (r.get("per_dataset") or {}).items()
               for room in part["rooms"]}
    rng = np.random.default_rng(seed)
    maes: List[Dict[tuple, Dict[str, float]]] = [{} for _ in range(num_resamples)]
    for keys in by_split.values():
        rooms = sorted({room for key in keys for per_room in values[key].values() for room in per_room})
        counts = np.zeros((num_resamples, len(rooms)))
        for name in sorted({stratum.get(room, "") for room in rooms}):
            columns = [i for i, room in enumerate(rooms) if stratum.get(room, "") == name]
            counts[:, columns] = resample_counts(len(columns), num_resamples, rng)
        for key in keys:
            w = np.asarray([weights[key].get(room, 0) if weighted else 1 for room in rooms], np.float64)
            for method, per_room in values[key].items():
                resampled = resampled_means(per_room, rooms, w, counts)
                for r in range(num_resamples):
                    maes[r].setdefault(key, {})[method] = float(resampled[r])
    taus, rhos = [], []
    for per_setting in maes:
        per_setting = {k: {m: v for m, v in rows.items() if np.isfinite(v)} for k, rows in per_setting.items()}
        tau, rho = _agreement(per_setting, paper)
        taus.append(_mean_tau(tau))
        rhos.append(rho)
    return {"kendall_tau": percentile_interval(taus, level), "spearman_rho": percentile_interval(rhos, level),
            "resamples": num_resamples, "weighted_by": "images" if weighted else "rooms"}


def _setting_tables(records: Sequence[Mapping], paper: Mapping, paper_label: str, heading: str) -> List[str]:
    """One table per (protocol, shift) of ``records``, each followed by the paper's."""
    order, labels = list(COLUMNS), LABELS
    oracle = [m for m in METHODS if METHODS[m].oracle]
    ours, compared = _mean_over_seeds(records), comparisons(records)
    parts: List[str] = []
    for protocol, shift in sorted(ours, key=lambda k: (_protocol_rank(k[0]), _shift_rank(k[1]))):
        rows = _ordered(ours[(protocol, shift)], order)
        any_row = next(iter(rows.values()))
        parts += ["", f"## {heading}{protocol} · {shift}", "",
                  f"Ours: {any_row['num_images']} evaluated images, {any_row['seeds']} seed(s).", "",
                  _markdown_table(rows, labels, oracle,
                                  extra={m: _interval_text(i) for m, i in compared[(protocol, shift)]["vs_none"].items()},
                                  extra_header="ΔMAE vs no adaptation [95 % CI]")]
        pair = compared[(protocol, shift)]["ours_vs_best"]
        if pair is not None:
            verdict = "significant" if pair[1].significant else "not significant"
            parts += ["", f"Ours − best other non-oracle ({labels.get(pair[0], pair[0])}): MAE "
                          f"{_interval_text(pair[1])}, {verdict}."]
        paper_rows = paper.get((protocol, shift))
        if paper_rows:
            table_id = next(iter(paper_rows.values()))["table"]
            parts += ["", f"*{paper_label}, Table {table_id}:*", "",
                      _markdown_table(_ordered(paper_rows, order), labels, oracle)]
    return parts


def _summary_table(records: Sequence[Mapping], paper: Mapping) -> str:
    order = list(COLUMNS)
    ours = _mean_over_seeds(records)
    keys = sorted(ours, key=lambda k: (_protocol_rank(k[0]), _shift_rank(k[1])))
    summary_methods = [m for m in order if m != "no_adaptation" and any(m in ours[k] for k in keys)]
    header = "| protocol · shift | " + " | ".join(summary_methods) + " | paper: ours |"
    lines = [header, "|" + "---|" * (len(summary_methods) + 2)]
    for key in keys:
        rows = ours[key]
        if "no_adaptation" not in rows:
            continue
        base = rows["no_adaptation"]["MAE"]
        cells = [f"{100 * (rows[m]['MAE'] / base - 1):+.1f}%" if m in rows else "–" for m in summary_methods]
        p = paper.get(key, {})
        paper_cell = (f"{100 * (p['ours']['MAE'] / p['no_adaptation']['MAE'] - 1):+.1f}%"
                      if "ours" in p and "no_adaptation" in p else "–")
        lines.append(f"| {key[0]} · {key[1]} | " + " | ".join(cells) + f" | {paper_cell} |")
    return "\n".join(lines)


def _verdict(records: Sequence[Mapping], dataset: str) -> str:
    counts = significance_counts(records)
    beats, best = counts["ours_beats_none"], counts["ours_best"]
    sig = ((f", {beats[1]}/{beats[2]} with a 95 % interval excluding zero", f", {best[1]}/{best[2]} significantly "
            "ahead of the next best") if beats[1] is not None else (" (no per-room values: no intervals)", ""))
    text = (f"Ours better than no adaptation in {beats[0]}/{beats[2]} settings as measured{sig[0]}; best "
            f"non-oracle method in {best[0]}/{best[2]} as measured{sig[1]}.")
    agreement = paper_agreement(records, dataset)
    if agreement is not None:
        spread = agreement_intervals(records, dataset)
        tau_ci = rho_ci = ""
        if spread is not None:
            tau_ci = " ({:.2f} to {:.2f})".format(*spread["kendall_tau"])
            rho_ci = " ({:.2f} to {:.2f})".format(*spread["spearman_rho"])
        text += (f" Agreement with the paper's tables ({_PAPER_LABELS.get(dataset, dataset)}): method ranking per "
                 f"setting, mean Kendall τ = {agreement['kendall_tau']:.2f}{tau_ci} over {agreement['settings']} "
                 f"settings; ours' relative MAE change across settings, Spearman ρ = "
                 f"{agreement['spearman_rho']:.2f}{rho_ci}")
        text += (f"; in brackets, the central 95 % over {spread['resamples']} resamples of the rooms "
                 f"({'image-weighted' if spread['weighted_by'] == 'images' else 'rooms weighted equally'}; "
                 f"`report.agreement_intervals`)." if spread is not None else ".")
        here, there, pairs = agreement["beats_none"]
        if pairs:
            text += (f" Non-oracle methods better than no adaptation: {here}/{pairs} (setting, method) pairs here, "
                     f"{there}/{pairs} in the paper.")
    return text


def tables_markdown(records: Sequence[Mapping]) -> str:
    """The whole ``tables.md`` text: the pooled tables, then each target data set's."""
    first = records[0]
    parts = [
        "# Sweep results",
        "",
        f"Preset `{first['config']['preset']}` · config `{first['config_hash']}` · code `{first['code_version']}` · "
        f"jax {first['jax_version']} · {first['device']}.",
        "",
        "Our numbers are on the embedded procedural benchmark (`pcal_jax.data`); each table is followed by the "
        f"paper's own numbers for the same setting on real data, **labelled as the paper's**, for comparison of "
        "trends only — they are different data and never mixed with ours. Bold: best non-oracle value. Metrics "
        "are per-image means averaged over images, then over seeds. The last column is the MAE difference to no "
        "adaptation with a 95 % paired bootstrap interval over rooms (the unit a method adapts on; seeds "
        "averaged per room); † marks an interval that excludes zero.",
    ]
    names = dataset_names(records)
    if names:
        parts += ["", f"Target data sets: {', '.join(names)} (`pcal_jax.data.domains`: what each imitates). "
                      "First the aggregate, pooled over all their images as the paper's aggregated tables are, "
                      "then each on its own beside the paper's table for its real counterpart."]
    views = [("aggregated", records, "")] + [(n, dataset_records(records, n), f"{n} · ") for n in names]
    summaries = []
    for name, subset, heading in views:
        paper = load_paper_rows(PAPER_DATASETS.get(name, name))
        parts += _setting_tables(subset, paper, _PAPER_LABELS.get(name, PAPER_LABEL), heading)
        summaries += ["", f"### {'aggregated' if not heading else name}", "", _summary_table(subset, paper), "",
                      _verdict(subset, name)]
    parts += ["", "## Summary: relative MAE change vs no adaptation", "",
              "Negative is better. `paper` columns are the paper's own relative change on real data."]
    parts += summaries + [""]
    return "\n".join(parts)


_PROTOCOL_ORDER = ("online", "offline_5pct", "offline_10pct", "continual")


def _protocol_rank(p: str) -> int:
    return _PROTOCOL_ORDER.index(p) if p in _PROTOCOL_ORDER else len(_PROTOCOL_ORDER)


def _shift_rank(s: str) -> int:
    return ONLINE_SHIFTS.index(s) if s in ONLINE_SHIFTS else len(ONLINE_SHIFTS)


def summary(records: Sequence[Mapping]) -> str:
    """A few lines for stdout: per method, mean MAE over online shifts and wins vs no adaptation."""
    ours = _mean_over_seeds(records)
    online = [k for k in ours if k[0] == "online"]
    methods = sorted({m for k in ours for m in ours[k]})
    lines = ["method               mean MAE (online)   beats no_adaptation (all cells)"]
    for m in methods:
        maes = [ours[k][m]["MAE"] for k in online if m in ours[k]]
        wins = [ours[k][m]["MAE"] < ours[k]["no_adaptation"]["MAE"] for k in ours if m in ours[k] and "no_adaptation" in ours[k]]
        mean = f"{np.mean(maes):.4f}" if maes else "   –  "
        lines.append(f"{m:<20} {mean:>10}          {sum(wins)}/{len(wins)}")
    counts = significance_counts(records)
    (beats, beats_sig, n), (best, best_sig, _) = counts["ours_beats_none"], counts["ours_best"]
    if n and beats_sig is not None:
        lines.append(f"ours vs no_adaptation: better in {beats}/{n} settings ({beats_sig}/{n} significant); "
                     f"best non-oracle in {best}/{n} ({best_sig}/{n} significant)")
    return "\n".join(lines)


def save_figure(fig: Figure, path: Path, *, dpi: int = 110) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically (a killed run never leaves half a file)."""
    # Figures are made with matplotlib's object API (no pyplot): no backend to choose, nothing
    # global to close, and importing this module leaves a notebook's backend alone.
    buffer = _io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
    return io.atomic_write_bytes(path, buffer.getvalue())


def mae_figure(records: Sequence[Mapping], path: Path) -> Path:
    """Grouped bars: MAE per online shift (x) and method (colour)."""
    ours = _mean_over_seeds(records)
    keys = sorted(ours, key=lambda k: (_protocol_rank(k[0]), _shift_rank(k[1])))
    methods = [m for m in COLUMNS if any(m in ours[k] for k in keys)]
    fig = Figure(figsize=(max(6, 1.2 * len(keys)), 4))
    ax = fig.subplots()
    width = 0.8 / max(1, len(methods))
    for i, m in enumerate(methods):
        x = [j + i * width for j, k in enumerate(keys) if m in ours[k]]
        y = [ours[k][m]["MAE"] for k in keys if m in ours[k]]
        ax.bar(x, y, width, label=LABELS[m])
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(keys))])
    ax.set_xticklabels([f"{p}\n{s}" for p, s in keys], rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("MAE (m)")
    ax.set_title("MAE per setting (embedded benchmark)")
    ax.legend(fontsize=6, ncol=2)
    return save_figure(fig, path)


def qualitative_figures(out: Path) -> List[Path]:
    """One panel per (protocol, shift): input, GT, no-adaptation, ours and their error maps."""
    folder = out / "qualitative"
    if not folder.exists():
        return []
    panels: Dict[str, Dict[str, dict]] = defaultdict(dict)
    for file in sorted(folder.glob("*.npz")):
        arrays, meta = io.load_arrays(file)
        parts = meta["cell"].split("/")  # protocol/shift/method[/dataD]/seedS
        if len(parts) != 4:
            continue  # another data seed's rooms: the panels show the benchmark's own
        protocol, shift, method, _ = parts
        panels[f"{protocol}_{shift}"].setdefault(method, arrays)  # the first seed
    written = []
    for name, methods in sorted(panels.items()):
        if not {"no_adaptation", "ours"} <= set(methods):
            continue
        base, ours = methods["no_adaptation"], methods["ours"]
        vmax = float(max(base["gt"].max(), 1e-3))
        fig = Figure(figsize=(8, 6))
        axes = fig.subplots(3, 2)
        shown = [
            (base["image"], "input"), (base["gt"], "ground truth"),
            (base["pred"], "no adaptation"), (ours["pred"], "ours"),
            (np.abs(base["pred"] - base["gt"]) * (base["gt"] > 0), "|error| no adaptation"),
            (np.abs(ours["pred"] - ours["gt"]) * (ours["gt"] > 0), "|error| ours"),
        ]
        err_max = float(max(shown[4][0].max(), shown[5][0].max(), 1e-3))
        for ax, (img, title) in zip(axes.ravel(), shown):
            if img.ndim == 3:
                ax.imshow(np.clip(img, 0, 1))
            elif title.startswith("|error|"):
                ax.imshow(img, cmap="magma", vmin=0, vmax=err_max)
            else:
                ax.imshow(img, cmap="viridis", vmin=0, vmax=vmax)
            ax.set_title(title, fontsize=8)
            ax.axis("off")
        fig.suptitle(name.replace("_", " ", 1))
        written.append(save_figure(fig, out / f"qualitative_{name}.png"))
    return written


def write_report(records: Sequence[Mapping], out: Path) -> List[Path]:
    """Write tables.md and the figures for ``records``; returns the paths written."""
    if not records:
        return []
    out = Path(out)
    written = [io.atomic_write_text(out / "tables.md", tables_markdown(records))]
    written.append(mae_figure(records, out / "mae_per_shift.png"))
    written += qualitative_figures(out)
    return written


# --------------------------------------------------------------------------------------
# The results file: append-only JSONL, robust to a kill mid-write (the sweep writes it).
# --------------------------------------------------------------------------------------


def read_cells(path: Path, *, repair: bool = True) -> Dict[str, dict]:
    """Finished cells of a ``cells.jsonl`` by cell id: the one reader of the sweep's results.

    Only the last line can be torn (lines are appended whole and fsync'd): it is ignored, and
    with ``repair`` removed from the file so appends stay whole. Any other unparsable line, or a
    line without a ``cell`` id, means the file was edited: that is an error, not something to skip.
    """
    if not path.exists():
        return {}
    raw = path.read_bytes()
    lines = raw.split(b"\n")
    complete, tail = lines[:-1], lines[-1]  # tail is b"" when the file ends with a newline
    done = {}
    for number, line in enumerate(complete, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            raise SystemExit(f"error: {path} line {number} is not valid JSON; fix it or rerun with --fresh")
        if not isinstance(record, dict) or "cell" not in record:
            raise SystemExit(f"error: {path} line {number} has no 'cell' id; fix it or rerun with --fresh")
        done[record["cell"]] = record
    if tail.strip() and repair:
        # A kill during the write of the last line: drop the fragment so appends stay whole.
        io.atomic_write_bytes(path, b"".join(line + b"\n" for line in complete))
    return done


def results_files(out: Path) -> List[Path]:
    """The result files of a sweep folder: ``cells.jsonl`` and every shard's ``cells.shard-K-of-N.jsonl``."""
    return [p for p in [out / "cells.jsonl"] + sorted(out.glob("cells.shard-*-of-*.jsonl")) if p.exists()]


def read_results(out: Path, *, own: Path | None = None) -> Dict[str, dict]:
    """Every finished cell of a sweep folder, merged over its result files (one per shard).

    Only ``own`` (the file this process appends to) has its torn last line removed; the other
    files may be in use by other shards, so their torn tails are only ignored.
    """
    done: Dict[str, dict] = {}
    for path in results_files(out):
        for cell, record in read_cells(path, repair=path == own).items():
            done.setdefault(cell, record)
    return done


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--out"]:
        argv = argv[1:]
    if len(argv) != 1:
        raise SystemExit("usage: python -m experiments.report [--out] RESULTS_DIR")
    out = Path(argv[0])
    if not results_files(out):
        raise SystemExit(f"error: no cells.jsonl or cells.shard-*.jsonl in {out}")
    records = list(read_results(out).values())
    for p in write_report(records, out):
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
