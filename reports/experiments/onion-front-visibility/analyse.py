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


def samples(path):
    """The samples of one `score --samples` file (or its .gz)."""
    with (gzip.open(path, 'rt') if path.endswith('.gz') else open(path)) as f:
        for line in f:
            yield json.loads(line)


def labels(dataset):
    """(episode, record) for every step of DATASET's labels.jsonl files, in order."""
    root = os.path.join(dataset, 'episodes')
    for ep in sorted(os.listdir(root)):
        for line in open(os.path.join(root, ep, 'labels.jsonl')):
            yield ep, json.loads(line)


def by_condition(paths):
    """(file, condition) -> its samples in step order."""
    rows = defaultdict(list)
    for p in paths:
        for s in samples(p):
            rows[(p, s['condition'])].append(s)
    return {k: sorted(v, key=lambda s: s['step']) for k, v in rows.items()}


def flags(dataset):
    """(episode, step) -> {flag: set of cameras where it holds}."""
    out = {}
    for ep, d in labels(dataset):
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
        for s in samples(p):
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


def smoothed(paths, rows):
    """A crude test of carrying evidence over time: each sample's status becomes the most frequent
    fused status label of the last k steps (ties to the latest), per fold and condition."""
    conditions = ['clean', 'front:dead', 'front:overexpose']
    print('\n**status with the mode of the last k fused labels** (accuracy; drops against clean):\n')
    print('| k (steps) | ' + ' | '.join(conditions) + ' | drop, front dead | drop, front overexposed |')
    print('| --- | ' + ' | '.join('---' for _ in conditions) + ' | --- | --- |')
    for k in (1, 5, 9, 15, 25):
        acc = {}
        for c in conditions:
            right = n = 0
            for p in paths:
                ss = rows[(p, c)]
                for i, s in enumerate(ss):
                    past = [x['predicted']['status'] for x in ss[max(0, i - k + 1):i + 1]
                            if x['step'] > s['step'] - k]
                    count = {q: past.count(q) for q in past}
                    best = max(count.values())
                    label = next(q for q in reversed(past) if count[q] == best)
                    right += label == s['truth']['status']
                    n += 1
            acc[c] = 100 * right / n
        print(f'| {k} | ' + ' | '.join(f'{acc[c]:.2f}' for c in conditions)
              + f' | {acc["front:dead"] - acc["clean"]:+.2f} | {acc["front:overexpose"] - acc["clean"]:+.2f} |')


def filtered(dataset, paths, rows):
    """Carrying the evidence rather than the labels: a forward filter over each episode's steps,
    per head, the fused probabilities of each step taken as its evidence, with a sticky
    transition (stay with probability 1 - eps, else move to any other class equally), or with
    the transitions counted in the labels of the other episodes (the fold's training episodes;
    add-one smoothing), and in `hybrid` the probabilities divided by those episodes' class
    frequencies (a scaled likelihood, as hybrid network-HMM recognisers use). Needs `probs` in the samples (`score --samples` since session 27)."""
    import tomllib
    spec = tomllib.load(open(os.path.join(dataset, 'dataset.toml'), 'rb'))['spec']
    classes = {v['name']: v['classes'] for v in spec['state']}
    classes['action'] = spec['action']['classes']
    heads = list(classes)
    truth = defaultdict(list)
    for ep, d in labels(dataset):
        e = d['experts'][0]
        truth[ep].append({**e['state'], 'action': e['action']})

    def learned(test):
        """Per head, the transition matrix and the class frequencies counted in every episode
        but `test` (add-one smoothing)."""
        out = {}
        for h in heads:
            index = {c: i for i, c in enumerate(classes[h])}
            t = [[1.0] * len(index) for _ in index]
            freq = [1.0] * len(index)
            for ep, seq in truth.items():
                if ep != test:
                    for a in seq:
                        freq[index[a[h]]] += 1
                    for a, b in zip(seq, seq[1:]):
                        t[index[a[h]]][index[b[h]]] += 1
            out[h] = ([[x / sum(r) for x in r] for r in t], [x / sum(freq) for x in freq])
        return out

    if any('probs' not in s for ss in rows.values() for s in ss):
        return
    shown = ['clean', 'front:dead', 'front:overexpose', 'side:dead', 'top:dead']
    conditions = shown + sorted({c for _, c in rows} - set(shown))
    print('\n**Through a forward filter over the fused probabilities**: accuracy clean, then the'
          ' drop under each condition (onion_loc / eef_loc / status / action):\n')
    print('| eps | clean | ' + ' | '.join(shown[1:]) + ' | checks over, of all conditions in the files |')
    print('| --- | --- | ' + ' | '.join('---' for _ in shown[1:]) + ' | --- |')
    for eps in (None, 0.3, 0.1, 0.03, 0.01, 'learned', 'hybrid'):
        acc = {}
        for c in conditions:
            right, n = defaultdict(int), 0
            for p in paths:
                belief, last, t = {}, None, None
                for s in rows[(p, c)]:
                    n += 1
                    if eps in ('learned', 'hybrid') and t is None:
                        t = learned(s['episode'])
                    for h in heads:
                        k = len(classes[h])
                        evidence = s['probs'][h] or [1 / k] * k
                        if eps == 'hybrid':
                            # The posterior over the class frequency: a scaled likelihood.
                            evidence = [max(e, 1e-6) / f for e, f in zip(evidence, t[h][1])]
                        b = belief.get(h)
                        if eps is None or b is None or s['step'] != last + 1:
                            prior = t[h][1] if eps == 'hybrid' else [1 / k] * k
                        elif eps in ('learned', 'hybrid'):
                            prior = [sum(b[i] * t[h][0][i][j] for i in range(k)) for j in range(k)]
                        else:
                            prior = [(1 - eps) * x + eps * (1 - x) / (k - 1) for x in b]
                        post = [a * e for a, e in zip(prior, evidence)]
                        z = sum(post) or 1.0
                        belief[h] = [x / z for x in post]
                        label = max(range(k), key=lambda i: belief[h][i])
                        right[h] += classes[h][label] == s['truth'][h]
                    last = s['step']
            acc[c] = [100 * right[h] / n for h in heads]
        cells = [' / '.join(f'{x:.2f}' for x in acc['clean'])]
        for c in shown[1:]:
            cells.append(' / '.join(f'{a - b:+.2f}' for a, b in zip(acc[c], acc['clean'])))
        over = sum(a - b < -(5 if c.endswith(':dead') else 3)
                   for c in conditions[1:] for a, b in zip(acc[c], acc['clean']))
        cells.append(f'{over} of {4 * (len(conditions) - 1)}')
        name = {None: 'none', 'learned': 'learned', 'hybrid': 'hybrid'}.get(eps) or f'{eps:g}'
        print(f'| {name} | ' + ' | '.join(cells) + ' |')

main()
rows = by_condition(sys.argv[2:])
smoothed(sys.argv[2:], rows)
filtered(sys.argv[1], sys.argv[2:], rows)
