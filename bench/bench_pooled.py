"""Pooled clutter figures over several ``bench_eval.py`` runs (one ``--out`` folder per seed).

Each cell is read from every OUT folder that holds it; round k of seed s is
paired only with round k of the same seed (its index is offset per folder),
so the paired bootstrap of :func:`cpn_eval.eval_metrics.paired_difference`
resamples whole rounds across all the seeds. Prints one JSON document: each
cell's pooled summary and, for every ``--cell A --against B``, A's GSR and DR
minus B's with 95 % intervals (fractions, not %), and how many of the paired
rounds were made in the same environment (a warning on stderr when some were
not: ``cpn_data.environment``).

    python bench/bench_pooled.py --out out_seed0 --out out_seed1 --out out_seed2 \\
        --cell hand_packed_5_cpn_clean --against hand_packed_5_antipodal_clean
    python bench/bench_pooled.py --out s4_seed0 --out s4_seed1 --against-out out_seed0 --against-out out_seed1 \\
        --cell hand_packed_5_cpn_clean --against hand_packed_5_cpn_clean   # the same cell, other settings
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpn_eval.clutter import read_records  # noqa: E402
from cpn_eval.eval_metrics import paired_difference, summarize  # noqa: E402

OFFSET = 10 ** 6  # round indices of the k-th OUT folder start at k * OFFSET


def pooled(outs: list[Path], cell: str) -> list[dict]:
    """Every finished round of ``cell`` in the ``outs`` folders, indices offset per folder."""
    return [dict(r, index=k * OFFSET + int(r["index"]))
            for k, out in enumerate(outs) for r in read_records(out / cell / "rounds")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, action="append", required=True, help="a bench_eval --out folder (repeat)")
    ap.add_argument("--cell", action="append", required=True, help="cell name, e.g. hand_packed_5_cpn_clean")
    ap.add_argument("--against", action="append", required=True, help="the baseline cell of each --cell")
    ap.add_argument("--against-out", type=Path, action="append", default=None,
                    help="read the baselines from these folders instead, the k-th paired with the k-th --out "
                         "(the same seeds run with other settings, say another --config or --checkpoint)")
    args = ap.parse_args()
    base_outs = args.against_out or args.out
    if len(base_outs) != len(args.out):
        ap.error(f"give one --against-out per --out ({len(args.out)} and {len(base_outs)})")
    if len(args.cell) != len(args.against):
        ap.error(f"give one --against per --cell ({len(args.cell)} cells, {len(args.against)} baselines)")
    for out in args.out + (args.against_out or []):
        if not out.is_dir():
            ap.error(f"--out {out}: no such folder")
    result = []
    for cell, base in zip(args.cell, args.against):
        a, b = pooled(args.out, cell), pooled(base_outs, base)
        if not a or not b:
            ap.error(f"no finished rounds of {cell if not a else base} in the --out folders")
        pair = paired_difference(a, b)
        if pair["environments"]["different"]:
            print(f"warning: {pair['environments']['different']} of the {pair['rounds']} paired rounds of {cell} "
                  f"and {base} were made in different environments (other machine or package versions): "
                  "they share their draws, not their settling", file=sys.stderr)
        result.append({"cell": cell, "against": base, "summary": summarize(a), "against_summary": summarize(b),
                       **pair})
    print(json.dumps({"outs": [str(o) for o in args.out], "against_outs": [str(o) for o in base_outs],
                      "pairs": result}, indent=1))


if __name__ == "__main__":
    main()
