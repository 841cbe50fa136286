#!/usr/bin/env bash
# Everything the Ant study needed after its first branches, in order, one runner at a time (docs/results.md,
# "When does Collaborative Adaptation help on the Ant?"); rerun it to resume: a finished run is skipped, a stopped
# one resumes.
#   1. the study's branches on seeds 4 and 5 (run_study.sh);
#   2. Table II's MQF seeds 4 and 5 to episode 16000, then their CA-MQF branches (the zeroed leg);
#   3. the study's branches on seeds 6 and 7, then on seed 8.
# It survives a lost workdir. The study's runs committed under results/ant_study/runs/ are copied into the workdir
# first, so the runner skips them; a Table II run committed under results/ant_protocol/runs/ is skipped here. A team
# whose malfunction.pt is gone is trained again to that file and stopped there (team below): the same seed on the
# same CPU model trains the same team (results/history/ant_study/README.md compares the logs).
# Usage, from the repository root:
#   results/ant_study/run_rest.sh /work/snap24 /work/snap25 /work/ant36
# (the pre-training's snapshot, ced71fc; the branches' snapshot, 21b4b68; the workdir). SIGTERM to the runner that is
# running stops the chain (exit 130).
set -u
pretrain_snapshot=$1 branch_snapshot=$2 workdir=$3
protocol=(--total-episodes 16000 --malfunction-episode 8000 --eval-every 200 --eval-episodes 20 --test-episodes 500
    --checkpoint-every 500)
runner=(python tools/runner.py --protocol ant --workers 2 --workdir "$workdir")
poll=${RUN_REST_POLL_S:-30}  # seconds between looks for a team's malfunction.pt (tests make it short)

stop_if_interrupted() { [ "$1" -eq 130 ] && exit 130; return 0; }

team() {  # the seeds' MQF runs to their malfunction.pt (the protocol's pre-training), then stopped there
    local seed missing=()
    for seed in "$@"; do [ -f "$workdir/runs/ant__mqf__$seed/malfunction.pt" ] || missing+=("$seed"); done
    [ ${#missing[@]} -eq 0 ] && return 0
    "${runner[@]}" --methods mqf --seeds "${missing[@]}" --scripts-dir "$pretrain_snapshot" -- "${protocol[@]}" &
    local pid=$! all=0
    while kill -0 "$pid" 2>/dev/null; do
        all=1
        for seed in "${missing[@]}"; do [ -f "$workdir/runs/ant__mqf__$seed/malfunction.pt" ] || all=0; done
        [ $all -eq 1 ] && break
        sleep "$poll"
    done
    if [ $all -eq 1 ]; then
        kill -TERM "$pid"  # the runner stops its runs with a checkpoint; a run that goes on later resumes exactly
        wait "$pid"
        return 0
    fi
    wait "$pid"
    stop_if_interrupted $?
    echo "error: the runner ended before every malfunction.pt of seeds ${missing[*]} was written" >&2
    exit 1
}

study() {  # the study's branches on the seeds (run_study.sh), their teams first
    local done=0 seed
    for seed in "$@"; do done=$((done + $(ls -d results/ant_study/runs/study-*__"$seed" 2>/dev/null | wc -l))); done
    [ $done -ge $((5 * $#)) ] && return 0  # five branches a seed: two failures x (MQF, CA-MQF), the second graph
    team "$@"
    results/ant_study/run_study.sh "$branch_snapshot" "$workdir" "$@"
    stop_if_interrupted $?
}

mkdir -p "$workdir/runs"
for run in results/ant_study/runs/*/; do
    name=$(basename "$run")
    [ -f "$run/summary.json" ] && [ ! -e "$workdir/runs/$name" ] && cp -r "$run" "$workdir/runs/$name"
done

study 4 5

for method in mqf ca-mqf; do
    seeds=()
    for seed in 4 5; do [ -f "results/ant_protocol/runs/ant__${method}__$seed/summary.json" ] || seeds+=("$seed"); done
    [ ${#seeds[@]} -eq 0 ] && continue
    if [ "$method" = mqf ]; then
        "${runner[@]}" --methods mqf --seeds "${seeds[@]}" --scripts-dir "$pretrain_snapshot" -- "${protocol[@]}"
    else
        team "${seeds[@]}"  # a CA-MQF branch needs its team's malfunction.pt: trained again if the workdir lost it
        "${runner[@]}" --methods ca-mqf --seeds "${seeds[@]}" --scripts-dir "$branch_snapshot" -- "${protocol[@]}"
    fi
    stop_if_interrupted $?
done

study 6 7
study 8
