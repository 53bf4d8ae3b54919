"""The checks of this directory's report beside the committed onion report's.

python3 compare.py   (from anywhere; reads ./report.json and ../../onion_sorting/report.json)
"""

import json
import pathlib

HERE = pathlib.Path(__file__).resolve().parent
OURS = json.loads((HERE / "report.json").read_text())
BASE = json.loads((HERE.parents[1] / "onion_sorting/report.json").read_text())


def fmt(xs):
    return " / ".join(f"{x:.2f}" for x in xs)


def passed(report):
    return sum(a["pass"] for a in report["acceptance"]), len(report["acceptance"])


print("checks passed: here %d of %d, committed %d of %d" % (passed(OURS) + passed(BASE)))
print()
print("clean means (onion_loc / eef_loc / status / action)")
base_rows = {r["name"]: r for r in BASE["rows"]}
for r in OURS["rows"]:
    b = base_rows.get(r["name"])
    print(f"  {r['name']:<32} here {fmt(r['mean'])}   committed {fmt(b['mean']) if b else '-'}")
print()
print("checks, here against committed (value, limit)")
base_checks = {(a["what"], a["head"]): a for a in BASE["acceptance"]}
for a in OURS["acceptance"]:
    b = base_checks[(a["what"], a["head"])]
    mark = "" if a["pass"] == b["pass"] else "   <- differs"
    print(
        f"  {'ok  ' if a['pass'] else 'FAIL'} {a['what']:<48} {a['head']:<10}"
        f" {a['value']:+7.2f} (committed {b['value']:+7.2f}, {'ok' if b['pass'] else 'FAIL'})"
        f" limit {a['limit']:g}{mark}"
    )
print()
print(
    "fold seconds summed: here %.0f, committed %.0f (the committed sum covers 35 folds, here 25)"
    % (OURS["fold_seconds"], BASE["fold_seconds"])
)
