"""The degrade fraction's choice on the validation episodes, then (if 0.5 wins) the checks.

python3 analyse.py DIR   (DIR holds test_K_0.3.json, valid_K_P.json and, once chosen,
                          test_K_0.5.json)
"""

import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[3]
RESULTS = ROOT / "reports/onion_sorting/results"
FOLDS = range(5)
SETTINGS = ["0.3", "0.5"]
HEADS = ["onion_loc", "eef_loc", "status", "action"]
BASELINES = ["single_view_front", "single_view_side", "single_view_top", "no_gating"]


def load(path):
    return json.loads(pathlib.Path(path).read_text())


def accuracies(scores):
    return scores["state"] + [scores["action"]]


def right(scores):
    """Right decisions per head (every head is scored on every sample)."""
    return [round(a * scores["samples"]) for a in accuracies(scores)]


def mean(xs):
    return sum(xs) / len(xs)


def conditions(run):
    """Clean first, then the study's conditions in a fixed order."""
    return [("clean", run["clean"])] + sorted(run["robustness"].items())


def reproduced(d):
    """Each fold retrained at 0.3 scores as its committed fold result, clean and every condition."""
    for k in FOLDS:
        got, committed = load(d / f"test_{k}_0.3.json"), load(RESULTS / f"mvsa/fold{k}.json")
        same = got["clean"] == committed["clean"] and got["robustness"] == committed["robustness"]
        print(f"fold {k}: {'reproduces' if same else 'DIFFERS FROM'} the committed fold result")
        if not same:
            sys.exit("the study stops: a fold did not reproduce")


def choose(d):
    print("\nValidation episodes (world episodes 5-9): right decisions over the 5 models and "
          "the 4 heads")
    runs = {p: [load(d / f"valid_{k}_{p}.json") for k in FOLDS] for p in SETTINGS}
    names = [name for name, _ in conditions(runs["0.3"][0])]
    assert len(names) == 16, names
    print("| condition | " + " | ".join(SETTINGS) + " | 0.5 - 0.3 |")
    print("| --- " * (len(SETTINGS) + 2) + "|")
    totals = {p: 0 for p in SETTINGS}
    for i, name in enumerate(names):
        cells = []
        for p in SETTINGS:
            got = [conditions(r)[i] for r in runs[p]]
            assert all(g[0] == name for g in got)
            n = sum(sum(right(s)) for _, s in got)
            totals[p] += n
            cells.append(n)
        print(f"| {name} | " + " | ".join(str(c) for c in cells) + f" | {cells[1] - cells[0]:+d} |")
    print(f"| **total** | " + " | ".join(str(totals[p]) for p in SETTINGS)
          + f" | {totals['0.5'] - totals['0.3']:+d} |")
    chosen = "0.5" if totals["0.5"] > totals["0.3"] else "0.3"
    print(f"\nchosen: {chosen}")
    return chosen


def drops(d, prefix, p):
    """Descriptive: the mean over the 5 models of each condition's change from clean, per head."""
    runs = [load(d / f"{prefix}_{k}_{p}.json") for k in FOLDS]
    clean = [mean([100 * accuracies(r["clean"])[h] for r in runs]) for h in range(4)]
    print(f"\n{prefix} episodes at {p}: clean " + " / ".join(f"{c:.2f}" for c in clean))
    print("| condition | mean change (onion_loc / eef_loc / status / action) | over its limit |")
    print("| --- | --- | --- |")
    for cond in sorted(runs[0]["robustness"]):
        change = [mean([100 * accuracies(r["robustness"][cond])[h] for r in runs]) - clean[h]
                  for h in range(4)]
        limit = 5.0 if cond.endswith(":dead") else 3.0
        over = [HEADS[h] for h in range(4) if -change[h] > limit]
        print(f"| {cond} | " + " / ".join(f"{c:+.2f}" for c in change) + f" | "
              + (", ".join(over) or "") + " |")


def checks(d, p):
    """The report's 76 checks for the MVSA-Net folds at `p` against the committed baselines."""
    runs = [load(d / f"test_{k}_{p}.json") for k in FOLDS]
    clean = [mean([100 * accuracies(r["clean"])[h] for r in runs]) for h in range(4)]
    out = []
    for base in BASELINES:
        b = [load(RESULTS / f"{base}/fold{k}.json") for k in FOLDS]
        for h in range(4):
            value = clean[h] - mean([100 * accuracies(r["clean"])[h] for r in b])
            out.append((f"MVSA-Net - {base}", HEADS[h], value, 0.0, value > 0.0))
    for cond in sorted(runs[0]["robustness"]):
        limit = 5.0 if cond.endswith(":dead") else 3.0
        for h in range(4):
            value = clean[h] - mean([100 * accuracies(r["robustness"][cond])[h] for r in runs])
            out.append((f"drop with {cond}", HEADS[h], value, limit, value <= limit))
    passed = sum(c[4] for c in out)
    print(f"\nThe report's checks, test folds at {p} against the committed baselines: "
          f"{passed} of {len(out)} pass")
    print("clean: " + " / ".join(f"{v:.2f}" for v in clean))
    for what, head, value, limit, ok in out:
        if not ok or what.startswith("drop with front:overexpose"):
            print(f"  {'ok  ' if ok else 'OVER'} {what} {head}: {value:.2f} (limit {limit:g})")


def main():
    d = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else ".")
    reproduced(d)
    chosen = choose(d)
    for p in SETTINGS:
        drops(d, "valid", p)
    if chosen != "0.3":
        checks(d, chosen)


if __name__ == "__main__":
    main()
