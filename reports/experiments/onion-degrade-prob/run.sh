#!/usr/bin/env bash
# The study's trainings and scorings, two at once (README, "Protocol"). Run from the repository
# root after `STAGES=data bash scripts/reproduce-models.sh`; work files go to $WORK (default
# /tmp/degrade-prob), the score files to this directory's scores/, the timings to times.log.
#   bash reports/experiments/onion-degrade-prob/run.sh          # trainings and validation
#   bash reports/experiments/onion-degrade-prob/run.sh test 0.5 # once 0.5 is chosen
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
WORK=${WORK:-/tmp/degrade-prob}
DATA=.cache/datasets/onion_sorting
VALID=.cache/datasets/onion_sorting-valid
export RAYON_NUM_THREADS=1 ORT_DYLIB_PATH=$PWD/.cache/onnxruntime/libonnxruntime.so.1.31.1
T=$PWD/.cache/bin/mvsa-trainer
mkdir -p "$WORK" "$HERE/scores"

log() { echo "$*" >> "$HERE/times.log"; }

# Fold k's dataset: the dataset with episode k listed last (train's --holdout-every 5 holds out
# the fifth), everything else linked.
fold_data() {
    local k=$1 ds="$WORK/ds$1"
    if [ "$k" = 4 ]; then echo "$DATA"; return; fi
    if [ ! -d "$ds" ]; then
        mkdir -p "$ds"
        for e in "$DATA"/*; do
            [ "$(basename "$e")" = dataset.toml ] || ln -s "$PWD/$e" "$ds/$(basename "$e")"
        done
        python3 - "$DATA/dataset.toml" "$ds/dataset.toml" "$k" <<'EOF'
import re, sys
src, dst, k = sys.argv[1], sys.argv[2], int(sys.argv[3])
lines = open(src).read().split("\n")
names = re.findall(r'"([^"]+)"', lines[5])
assert lines[5].startswith("episodes") and len(names) == 5, lines[5]
order = [n for i, n in enumerate(names) if i != k] + [names[k]]
lines[5] = "episodes = [" + ", ".join(f'"{n}"' for n in order) + "]"
open(dst, "w").write("\n".join(lines))
EOF
    fi
    echo "$ds"
}

# Checkpoint names carry no dot (ck0_p03): before 2026-12-23 `--checkpoint ck0_0.3` wrote
# ck0_0.bpk, as `--checkpoint ck0_0.5` did.
# One fold at one fraction: train, score its test episodes (0.3: the reproduction check), score
# the validation episodes.
one() {
    local k=$1 p=$2 ds ck="$WORK/ck${1}_p${2/./}" s
    ds=$(fold_data "$k")
    if [ ! -f "$ck.json" ]; then
        s=$SECONDS
        "$T" train --domain onion_sorting --variant mvsa --data "$ds" --out "$WORK/m${k}_$p" \
            --checkpoint "$ck" --runs-per-step 8 --seed "$k" --holdout-every 5 \
            --degrade-prob "$p" --quiet > "$WORK/train${k}_$p.log" 2>&1
        log "fold $k at $p trained in $((SECONDS - s)) s"
    fi
    if [ "$p" = 0.3 ] && [ ! -s "$HERE/scores/test_${k}_$p.json" ]; then
        s=$SECONDS
        "$T" score --domain onion_sorting --checkpoint "$ck" --data "$ds" --holdout-every 5 \
            > "$WORK/test_${k}_$p.json"
        mv "$WORK/test_${k}_$p.json" "$HERE/scores/"
        log "fold $k at $p test scored in $((SECONDS - s)) s"
    fi
    if [ ! -s "$HERE/scores/valid_${k}_$p.json" ]; then
        s=$SECONDS
        "$T" score --domain onion_sorting --checkpoint "$ck" --data "$VALID" --holdout-every 1 \
            > "$WORK/valid_${k}_$p.json"
        mv "$WORK/valid_${k}_$p.json" "$HERE/scores/"
        log "fold $k at $p validation scored in $((SECONDS - s)) s"
    fi
}

# The test scoring of the chosen fraction, once.
test_of() {
    local k=$1 p=$2 s
    s=$SECONDS
    "$T" score --domain onion_sorting --checkpoint "$WORK/ck${k}_p${p/./}" --data "$(fold_data "$k")" \
        --holdout-every 5 > "$WORK/test_${k}_$p.json"
    mv "$WORK/test_${k}_$p.json" "$HERE/scores/"
    log "fold $k at $p test scored in $((SECONDS - s)) s"
}

export -f one test_of fold_data log
export HERE WORK DATA VALID T

if [ "${1:-}" = test ]; then
    for k in 0 1 2 3 4; do fold_data "$k" > /dev/null; done
    printf '%s\n' 0 1 2 3 4 | xargs -P 2 -I{} bash -c "test_of {} $2"
    exit
fi

if [ ! -d "$VALID" ]; then
    .cache/bin/mvsa-sim generate --domain onion_sorting --episodes 5 --episode-s 60 --seed 0 \
        --first-episode 5 --out "$VALID"
fi
for k in 0 1 2 3 4; do fold_data "$k" > /dev/null; done
for k in 0 1 2 3 4; do for p in 0.3 0.5; do echo "$k $p"; done; done \
    | xargs -P 2 -L 1 bash -c 'one "$0" "$1"'
