"""Which samples a lost front view costs, by what the other views see (README here).

python3 analyse.py DATASET SAMPLES...   # SAMPLES: `mvsa-trainer score --samples` files (or
                                        # their .gz), one a fold

Joins each scored sample with the simulator's per-camera flags in DATASET's labels.jsonl
(`eef_visible`, `blemish_visible`) and prints, per condition, the accuracy of eef_loc and
status in groups of samples by which cameras see the end effector (or the target's blemish).
"""
import gzip, json, os, sys
from collections import defaultdict

VIEWS = ['front', 'side', 'top']


def flags(dataset):
    """(episode, step) -> {flag: set of cameras where it holds}."""
    out = {}
    root = os.path.join(dataset, 'episodes')
    for ep in sorted(os.listdir(root)):
        for line in open(os.path.join(root, ep, 'labels.jsonl')):
            d = json.loads(line)
            seen = defaultdict(set)
            for cam, c in d['cameras'].items():
                for k, v in c.get('flags', {}).items():
                    if v:
                        seen[k].add(cam)
            out[(ep, d['step'])] = seen
    return out


def group(seen, flag):
    s = seen.get(flag, set())
    if s & {'side', 'top'}:
        return 'side or top'
    if 'front' in s:
        return 'front only'
    return 'none'


def main():
    dataset, paths = sys.argv[1], sys.argv[2:]
    f = flags(dataset)
    # (condition, head, group) -> [right, of]
    tally = defaultdict(lambda: [0, 0])
    # Front overexposed: (front kept by the health check, head) -> [right clean, right, of]
    kept = defaultdict(lambda: [0, 0, 0])
    # Unblemished targets: (condition, true eef_loc) -> [right, of]; (condition, predicted) -> n
    unblemished = defaultdict(lambda: [0, 0])
    wrong = defaultdict(int)
    by_key = {}
    for p in paths:
        for line in (gzip.open(p, 'rt') if p.endswith('.gz') else open(p)):
            s = json.loads(line)
            seen = f[(s['episode'], s['step'])]
            c = s['condition']
            key = (p, s['episode'], s['step'])
            if c == 'clean':
                by_key[key] = s
            elif c == 'front:overexpose':
                clean = by_key[key]
                for h in s['truth']:
                    k = kept[('front kept' if 'front' in s['present'] else 'front judged unfit', h)]
                    k[0] += clean['predicted'][h] == clean['truth'][h]
                    k[1] += s['predicted'][h] == s['truth'][h]
                    k[2] += 1
            ok = lambda h: s['predicted'][h] == s['truth'][h]
            for g in (group(seen, 'eef_visible'), 'all'):
                t = tally[(c, 'eef_loc', g)]
                t[0] += ok('eef_loc'); t[1] += 1
            truth = s['truth']['status']
            g = group(seen, 'blemish_visible') if truth == 'blemished' else truth
            for g in (g, 'all'):
                t = tally[(c, 'status', g)]
                t[0] += ok('status'); t[1] += 1
            if truth == 'unblemished':
                t = unblemished[(c, s['truth']['eef_loc'])]
                t[0] += ok('status'); t[1] += 1
                wrong[(c, s['predicted']['status'])] += 1
    conditions = ['clean', 'front:dead', 'front:overexpose', 'side:dead', 'top:dead']
    groups = {
        'eef_loc': ['side or top', 'front only', 'none', 'all'],
        'status': ['side or top', 'front only', 'none', 'unblemished', 'unknown', 'all'],
    }
    names = {'side or top': 'seen by side or top', 'front only': 'seen by the front only',
             'none': 'seen by no camera'}
    for head, gs in groups.items():
        what = 'end effector' if head == 'eef_loc' else 'blemish (blemished targets)'
        print(f'\n**{head}**, samples grouped by which cameras see the {what}:\n')
        print('| group | samples | ' + ' | '.join(conditions) + ' | front dead: points lost in the group, of all samples |')
        print('| --- | --- | ' + ' | '.join('---' for _ in conditions) + ' | --- |')
        total = tally[('clean', head, 'all')][1]
        for g in gs:
            n = tally[('clean', head, g)][1]
            if n == 0:
                continue
            acc = [100 * tally[(c, head, g)][0] / max(1, tally[(c, head, g)][1]) for c in conditions]
            lost = tally[('clean', head, g)][0] - tally[('front:dead', head, g)][0]
            label = names.get(g, g if g != 'all' else '**all**')
            if head == 'status' and g in ('unblemished', 'unknown'):
                label = f'status {g}'
            print(f'| {label} | {n} | ' + ' | '.join(f'{a:.1f}' for a in acc)
                  + f' | {100 * lost / total:+.2f} |')
    print('\n**status of unblemished targets**, by where the end effector is (its true eef_loc):\n')
    print('| eef_loc | samples | ' + ' | '.join(conditions) + ' |')
    print('| --- | --- | ' + ' | '.join('---' for _ in conditions) + ' |')
    for loc in ['at_home', 'on_conveyor', 'in_front', 'at_bin']:
        n = unblemished[('clean', loc)][1]
        if n:
            print(f'| {loc} | {n} | ' + ' | '.join(
                f'{100 * unblemished[(c, loc)][0] / max(1, unblemished[(c, loc)][1]):.1f}'
                for c in conditions) + ' |')
    print('\nUnblemished targets called: ' + '; '.join(
        f'{c}: ' + ', '.join(f'{k} {wrong[(c, k)]}' for k in ('unblemished', 'blemished', 'unknown'))
        for c in ('clean', 'front:dead')))
    heads = ['onion_loc', 'eef_loc', 'status', 'action']
    print('\n**Front overexposed**, samples by whether the view-health check kept the front frame'
          ' (accuracy clean -> overexposed, and the points of the whole drop each part makes):\n')
    print('| front frame | samples | ' + ' | '.join(heads) + ' |')
    print('| --- | --- | ' + ' | '.join('---' for _ in heads) + ' |')
    total = sum(kept[(w, 'action')][2] for w in ('front kept', 'front judged unfit'))
    for w in ('front judged unfit', 'front kept'):
        n = kept[(w, 'action')][2]
        cells = []
        for h in heads:
            rc, r, _ = kept[(w, h)]
            cells.append(f'{100 * rc / max(1, n):.1f} -> {100 * r / max(1, n):.1f} ({100 * (r - rc) / total:+.2f})')
        print(f'| {w} | {n} | ' + ' | '.join(cells) + ' |')


main()
