#!/usr/bin/env bash
# Regenerates the simulated datasets (.cache/datasets/, not committed), the shipped models
# (models/<domain>/) and the evaluation reports (reports/<domain>/) with the trainer's defaults.
#
# Idempotent and resumable: a complete dataset (one with its dataset.toml) or model directory
# (one with its manifest.json) is kept, and `mvsa-trainer evaluate` reuses every fold result
# already stored under reports/<domain>/results/ (delete one to recompute it).
#
#   scripts/reproduce-models.sh                 # everything, both domains
#   DOMAINS=patrol scripts/reproduce-models.sh  # one domain
#   STAGES="models" scripts/reproduce-models.sh # only some of: data models reports
#   RETRAIN=1 ...                               # retrain the shipped models even if present
#   JOBS=2 NICE=15 ...                          # folds trained at once; nice level of the jobs
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache="${MVSA_CACHE_DIR:-.cache}"
domains="${DOMAINS:-onion_sorting patrol}"
stages="${STAGES:-data models reports}"
jobs="${JOBS:-2}"
nice_level="${NICE:-15}"

# The datasets: seed 0, the simulator's default cameras (160x96; the trainer resizes to the
# spec's 60x100 input exactly as the fusion server does) and noise, one episode per fold.
#   onion_sorting: 5 episodes of 60 s = 3,000 synchronised steps (the paper's onion set has
#     2,873; at 20 s an episode saw two onions, and a fold's held-out episode 196 windows)
#   patrol: 5 episodes of 60 s = 3,000 steps, two robots each = 6,000 masked samples (at 20 s an
#     episode does not see every heading: the held-out one had no east at all)
dataset_args() {
  case "$1" in
    onion_sorting) echo "--episodes 5 --episode-s 60 --seed 0" ;;
    patrol) echo "--episodes 5 --episode-s 60 --seed 0" ;;
    *) echo "error: no dataset recipe for domain $1" >&2; return 1 ;;
  esac
}

# Multi-expert domains are masked with the shipped detector and trackers (as the fusion server
# runs them), never with the simulator's ground-truth boxes, in training and in scoring.
mask_args() {
  case "$1" in
    patrol) echo "--detector models/detectors/patrol" ;;
    *) echo "" ;;
  esac
}

# The shipped models' training beyond the trainer's defaults. The patrol model trains 1,600
# steps instead of 400: its heading, a cue a few pixels wide, is learnt slowly (held out at the
# defaults of 2026-12-18: 38.0 % at 400 steps, 62.8 % at 1,600; 76.2 % at 1,600 at those of
# 2026-12-21; trainer README, "The patrol heading is in the picture, and learnt slowly"). It is
# trained once, outside the cross-validation's budget.
model_args() {
  case "$1" in
    patrol) echo "--steps 1600" ;;
    *) echo "" ;;
  esac
}

has_stage() { [[ " $stages " == *" $1 "* ]]; }

bash scripts/setup-ort.sh
# The same build as the test suite (features unify identically, so nothing is compiled twice).
cargo build --locked --workspace --all-targets
# Long jobs run from a copy: another build in the shared target directory may replace the
# binaries while they run. Copied then renamed, so a copy already running is not overwritten.
mkdir -p "$cache/bin"
for bin in mvsa-trainer mvsa-sim; do
  cp target/debug/$bin "$cache/bin/.$bin.new"
  mv -f "$cache/bin/.$bin.new" "$cache/bin/$bin"
done
trainer="$cache/bin/mvsa-trainer"
sim="$cache/bin/mvsa-sim"

for domain in $domains; do
  data="$cache/datasets/$domain"
  if has_stage data && [ ! -f "$data/dataset.toml" ]; then
    echo "== dataset $domain -> $data"
    rm -rf "$data"
    # shellcheck disable=SC2046 # the recipe is a list of arguments
    nice -n "$nice_level" "$sim" generate --domain "$domain" $(dataset_args "$domain") --out "$data"
  fi
done

for domain in $domains; do
  data="$cache/datasets/$domain"
  model="models/$domain"
  if has_stage models && { [ -n "${RETRAIN:-}" ] || [ ! -f "$model/manifest.json" ]; }; then
    echo "== model $domain -> $model"
    # The manifest is written last, so an interrupted export leaves no manifest.json behind.
    rm -rf "$model"
    # Every 5th episode is held out; its accuracies land in the manifest's metrics (test/*).
    SECONDS=0
    # shellcheck disable=SC2046 # the recipe is a list of arguments
    nice -n "$nice_level" "$trainer" train --domain "$domain" --data "$data" --out "$model" \
      $(mask_args "$domain") $(model_args "$domain") --quiet
    echo "model $domain trained and exported in ${SECONDS} s"
  fi
done

# The cross-validation trains 35 (patrol 30) networks: at 12 runs per step it would take well over
# the issue's 2-hour budget, so it trains on 8 (two thirds of the cost; trainer README, "The
# defaults of 2026-12-18"). With the defaults of 2026-12-21 the onion report's folds sum to about
# 1 h 52 min over 2 jobs on an AMD EPYC of 2 cores, about twice that on a 2.0 GHz Intel Xeon
# (reports/onion_sorting/README.md), and the patrol report's to about 1 h 20 min on the AMD
# (reports/patrol/README.md). The shipped models keep the defaults.
eval_args=(--runs-per-step 8)

for domain in $domains; do
  data="$cache/datasets/$domain"
  if has_stage reports; then
    echo "== report $domain -> reports/$domain"
    SECONDS=0
    # shellcheck disable=SC2046 # the recipe is a list of arguments
    nice -n "$nice_level" "$trainer" evaluate --domain "$domain" --data "$data" \
      --out "reports/$domain" --jobs "$jobs" "${eval_args[@]}" $(mask_args "$domain") --quiet >/dev/null
    echo "report $domain written in ${SECONDS} s: reports/$domain/report.md"
  fi
done
