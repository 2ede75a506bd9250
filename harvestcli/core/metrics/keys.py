"""Pair prediction frame keys with ground-truth keys when the two were written from different folder levels.

`harvest segment S/color` names a frame `000000.png` where synth's `annotations.json` says `color/000000.png`.
A key matches exactly when it can; otherwise it matches the one GT key that ends with '/' + it, or that it ends
with '/' + (path separators compared as '/'). Two candidates, or two predictions landing on one GT key, are an
InputError naming both files: guessing would score one image's predictions against another's ground truth.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path


def _norm(key: str) -> str:
    return key.replace("\\", "/")


def _last(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def _suffix_match(a: str, b: str) -> bool:
    return a.endswith("/" + b) or b.endswith("/" + a)


def align_keys(pred_keys: Iterable[str], gt_keys: Iterable[str], *, pred_path: Path | str,
               gt_path: Path | str | None) -> dict[str, str]:
    """Prediction key → GT key for every prediction key that matches one (exactly, else by unique path suffix).

    Unmatched prediction keys are left out (the caller decides whether an extra frame is an error)."""
    from harvestcli.core.errors import InputError

    gt_list = list(gt_keys)
    gt_set = set(gt_list)
    out: dict[str, str] = {}
    owner: dict[str, str] = {}  # GT key → the prediction key that took it
    rest: list[str] = []
    for k in pred_keys:
        if k in gt_set:
            out[k] = k
            owner[k] = k
        else:
            rest.append(k)
    if not rest:
        return out
    by_last: dict[str, list[str]] = {}
    for g in gt_list:
        by_last.setdefault(_last(_norm(g)), []).append(g)
    gt_name = str(gt_path) if gt_path is not None else "the ground truth"
    for k in rest:
        nk = _norm(k)
        cands = [g for g in by_last.get(_last(nk), []) if _suffix_match(_norm(g), nk)]
        if not cands:
            continue
        # several candidates are ambiguous even when one is taken by an exact match: pairing by elimination
        # would score this frame against whichever image happens to be left
        if len(cands) > 1:
            shown = ", ".join(repr(h) for h in cands[:4]) + (" ..." if len(cands) > 4 else "")
            raise InputError(pred_path, f"frame key {k!r} matches several keys of {gt_name} by path suffix "
                             f"({shown}): write the predictions with the ground truth's keys")
        g = cands[0]
        if g in owner:
            raise InputError(pred_path, f"frame keys {owner[g]!r} and {k!r} both match {g!r} of {gt_name}")
        out[k] = g
        owner[g] = k
    return out
