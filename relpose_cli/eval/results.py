"""Evaluation results: per-sequence rows -> per-category and summary tables; shards merged.

Results are plain dicts (JSON-ready): the rows are the record, and every table is recomputed from
them, so shards merge by concatenating rows (`merge_results`).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import asdict, is_dataclass
from typing import Any

import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.log import logger

RESULT_FORMAT = "relpose.eval/1"


def check_nonempty(result: dict[str, Any], longest: int | None = None) -> None:
    """RelposeError if a (complete) result has no rows, saying why."""
    if result["rows"]:
        return
    ns = result["config"]["ns"]
    extra = f"; the longest sequence has {longest} frames" if longest is not None else ""
    raise RelposeError(
        f"nothing evaluated: every sequence has fewer frames than every N in {ns}{extra}"
    )


def _mean(values: Iterable[float]) -> float:
    vals = [v for v in values if not math.isnan(v)]
    return float(np.mean(vals)) if vals else float("nan")


METRIC_KEYS = ("acc15", "acc30", "auc30")


def summarise(rows: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Rows -> (per_category, summary) tables.

    per_category: mean over a category's sequences, per (method, N). summary: per (method, N)
    and group ('seen', 'unseen', 'other', and 'all'), the unweighted mean over categories.
    """
    by_cat: dict[tuple[str, int, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_cat[(r["method"], r["n"], r["category"])].append(r)
    per_category = []
    for (method, n, cat), rs in sorted(by_cat.items()):
        entry = {"method": method, "n": n, "category": cat, "group": rs[0]["group"]}
        entry.update({k: _mean(r[k] for r in rs) for k in METRIC_KEYS})
        entry["sequences"] = len(rs)
        per_category.append(entry)
    groups: dict[tuple[str, int, str], list[dict[str, Any]]] = defaultdict(list)
    for c in per_category:
        groups[(c["method"], c["n"], c["group"])].append(c)
        groups[(c["method"], c["n"], "all")].append(c)
    summary = []
    for (method, n, group), cs in sorted(groups.items()):
        entry = {"method": method, "n": n, "group": group}
        entry.update({k: _mean(c[k] for c in cs) for k in METRIC_KEYS})
        entry["categories"] = len(cs)
        entry["sequences"] = sum(c["sequences"] for c in cs)
        summary.append(entry)
    return per_category, summary


def _row_key(r: dict[str, Any]) -> tuple[str, int, str, str]:
    return (r["method"], r["n"], r["category"], r["sequence"])


def build_result(
    rows: list[dict[str, Any]], cfg: Any, skipped: dict[str, int],
    sequences: int,
) -> dict[str, Any]:
    """Assemble the JSON result: config (an EvalConfig or its dict), counts, sorted rows and
    the tables derived from them."""
    rows = sorted(rows, key=_row_key)
    per_category, summary = summarise(rows)
    config = asdict(cfg) if is_dataclass(cfg) else dict(cfg)
    config["ns"] = list(config["ns"])
    config["methods"] = list(config["methods"])
    config["shard"] = list(config["shard"])
    return {
        "format": RESULT_FORMAT,
        "config": config,
        "sequences": sequences,
        "skipped_too_short": skipped,
        "summary": summary,
        "per_category": per_category,
        "rows": rows,
    }


_MERGE_MUST_MATCH = ("ns", "sampling", "methods", "seed", "image_size", "dataset", "extra")


def merge_results(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Combine shard results (same settings, disjoint sequences) into one result.

    Raises RelposeError if the settings differ, a shard is missing or repeated, or a sequence
    appears in two inputs.
    """
    if not results:
        raise RelposeError("nothing to merge")
    for r in results:
        if r.get("format") != RESULT_FORMAT:
            raise RelposeError(f"not a relpose eval result (format {r.get('format')!r})")
    base = results[0]["config"]
    for r in results[1:]:
        for key in _MERGE_MUST_MATCH:
            if r["config"].get(key) != base.get(key):
                raise RelposeError(
                    f"cannot merge results with different '{key}': "
                    f"{base.get(key)!r} vs {r['config'].get(key)!r}"
                )
    shards = sorted(tuple(r["config"]["shard"]) for r in results)
    m = shards[0][1]
    if any(s[1] != m for s in shards) or len(set(shards)) != len(shards):
        raise RelposeError(f"inconsistent shards: {', '.join(f'{k}/{mm}' for k, mm in shards)}")
    if len(shards) != m:
        have = {k for k, _ in shards}
        lost = [f"{k}/{m}" for k in range(m) if k not in have]
        raise RelposeError(f"missing shard(s) {', '.join(lost)}")
    rows: list[dict[str, Any]] = []
    seen: set[tuple[str, int, str, str]] = set()
    for r in results:
        for row in r["rows"]:
            key = _row_key(row)
            if key in seen:
                raise RelposeError(f"sequence {row['category']}/{row['sequence']} in two inputs")
            seen.add(key)
            rows.append(row)
    skipped = {
        n: sum(int(r["skipped_too_short"].get(n, 0)) for r in results)
        for n in results[0]["skipped_too_short"]
    }
    config = dict(base, shard=[0, 1])
    merged = build_result(rows, config, skipped, sum(int(r["sequences"]) for r in results))
    check_nonempty(merged)
    logger.info("merged %d shards: %d rows", len(results), len(rows))
    return merged
