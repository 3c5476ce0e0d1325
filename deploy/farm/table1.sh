#!/usr/bin/env bash
# Table I, end to end: the 120-trial study on the train set with headroom, params/tuned.toml from
# its best trial, and the evaluation of baseline and tuned (reports/table1).
#
#   deploy/farm/table1.sh            # from the repository root or anywhere; stop it at any time
#   deploy/farm/table1.sh            # ... and run it again: the study resumes where it stopped
#
# Steps (each one line of navstack; see deploy/farm/README.md, "Table I"):
#   1. navstack tune: study table1v2, 120 complete TPE trials with the paper's settings (seed 0),
#      suite train+clutter (E1 + E2 train and clutter-train seeds 100-107), the RTI solver and
#      tau's route time reference (params/tune_route.toml), one local worker with SLOTS slots.
#      Resumable: a study that already holds 120 complete trials returns at once. One worker: the
#      farm's re-run checks (which catch a lying worker) need a second worker and are dropped; on
#      one host two honest slots' runs of an episode have been seen to differ in the last bits of
#      the path length and, once, in the commands, which fails the trial (deploy/farm/README.md).
#   2. navstack tune report: best_params.toml of the study on the IPOPT baseline -> TUNED.
#   3. navstack eval: baseline and tuned on E1, E2, E3 (suite all) and E2 under the perturbed
#      plant, 3 seeds each, and the clutter evaluation worlds 0-99, 1 seed each (a hundred worlds
#      already vary what seeds would; FAMILY_REPEATS), with the study's convergence and
#      sensitivity. Resumable: episodes finished by the same code are in OUT/episodes.jsonl and
#      do not run again (lock-step: a re-run would give the same result).
#
# Environment: SLOTS (default 2), WORKERS (evaluation workers, default 2), NICE (default 10),
# STORAGE (default the study file in reports/table1), OUT (default reports/table1), TUNED (default
# params/tuned.toml), STUDY (default table1v2), TRIALS (default 120), WORLDS (default
# E1,E2,E3,clutter), SUITE (default all), REPEATS (default 3), FAMILY_REPEATS (default 1), STEPS (default "tune report eval":
# the steps to run). A small trial of the whole chain: TRIALS=3 WORLDS=E2,clutter SUITE=smoke with
# STUDY, STORAGE, OUT and TUNED of its own.
set -euo pipefail
cd "$(dirname "$0")/../.."

STUDY=${STUDY:-table1v2}
STORAGE=${STORAGE:-sqlite:///reports/table1/study.db}
OUT=${OUT:-reports/table1}
SLOTS=${SLOTS:-2}
WORKERS=${WORKERS:-2}
NICE=${NICE:-10}
TUNED=${TUNED:-params/tuned.toml}
TRIALS=${TRIALS:-120}
WORLDS=${WORLDS:-E1,E2,E3,clutter}
SUITE=${SUITE:-all}
REPEATS=${REPEATS:-3}
FAMILY_REPEATS=${FAMILY_REPEATS:-1}
STEPS=${STEPS:-tune report eval}
NAVSTACK=(nice -n "$NICE" python3 -m navstack.cli)

step() { [[ " $STEPS " == *" $1 "* ]]; }

if step tune; then
    "${NAVSTACK[@]}" tune --study "$STUDY" --storage "$STORAGE" --trials "$TRIALS" --suite train+clutter --seed 0 \
        --workers 1 --slots "$SLOTS" --base-params params/tune_route.toml --log-dir runs/farm-logs
fi

if step report; then
    "${NAVSTACK[@]}" tune report --study "$STUDY" --storage "$STORAGE" --out "$OUT/study" \
        --base-params params/baseline.toml
    {
        echo "# BO-tuned theta (study '$STUDY': Optuna TPE, seed 0, $TRIALS complete trials on suite train+clutter ="
        echo "# E1+E2 train + clutter-train seeds 100-107, tau with the route time reference; RTI while tuning,"
        echo "# evaluated with IPOPT like the baseline). Regenerate: deploy/farm/table1.sh"
        cat "$OUT/study/best_params.toml"
    } > "$TUNED"
fi

if step eval; then
    "${NAVSTACK[@]}" eval --params baseline=params/baseline.toml --params tuned="$TUNED" \
        --worlds "$WORLDS" --suite "$SUITE" --perturbed E2 --repeats "$REPEATS" --family-repeats "$FAMILY_REPEATS" --study "$STUDY" --storage "$STORAGE" \
        --workers "$WORKERS" --out "$OUT" --log-dir runs/eval-logs
fi
