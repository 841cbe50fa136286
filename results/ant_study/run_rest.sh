#!/usr/bin/env bash
# Everything the Ant study still needs after 2026-12-22, in order, one runner at a time (docs/results.md, "When
# does Collaborative Adaptation help on the Ant?"); rerun it to resume: done runs are skipped, a stopped one resumes.
#   1. the study's branches on seeds 4 and 5, then 6 and 7 (run_study.sh);
#   2. team 8: the protocol's MQF to its malfunction.pt (episode 8000), then stopped, since the study needs no more
#      of it; Table II's MQF seeds 4 and 5 go on to 16000 beside it, in the same runner;
#   3. Table II's CA-MQF seeds 4 and 5, branched from those teams;
#   4. the study's branches on seed 8.
# Usage, from the repository root:
#   results/ant_study/run_rest.sh /work/snap24 /work/snap25 /work/ant36
# (the pre-training's snapshot, ced71fc; the branches' snapshot, 21b4b68; the workdir). SIGTERM to the runner that is
# running stops the chain (exit 130).
set -u
pretrain_snapshot=$1 branch_snapshot=$2 workdir=$3
protocol=(--total-episodes 16000 --malfunction-episode 8000 --eval-every 200 --eval-episodes 20 --test-episodes 500
    --checkpoint-every 500)
study=results/ant_study/run_study.sh
team8=$workdir/runs/ant__mqf__8/malfunction.pt

stop_if_interrupted() { [ "$1" -eq 130 ] && exit 130; return 0; }

"$study" "$branch_snapshot" "$workdir" 4 5
stop_if_interrupted $?
"$study" "$branch_snapshot" "$workdir" 6 7
stop_if_interrupted $?

runner=(python tools/runner.py --protocol ant --workers 2 --workdir "$workdir")
if [ ! -f "$team8" ]; then
    # seed 8 first: it and seed 4 start together, seed 5 when a worker frees up
    "${runner[@]}" --methods mqf --seeds 8 4 5 --scripts-dir "$pretrain_snapshot" -- "${protocol[@]}" &
    pid=$!
    while kill -0 "$pid" 2>/dev/null && [ ! -f "$team8" ]; do sleep 30; done
    if [ -f "$team8" ]; then
        kill -TERM "$pid"  # the runner stops its runs with a checkpoint; seeds 4 and 5 resume below
        wait "$pid"
    else
        wait "$pid"
        stop_if_interrupted $?
        echo "error: the runner ended before $team8 was written" >&2
        exit 1
    fi
fi
"${runner[@]}" --methods mqf --seeds 4 5 --scripts-dir "$pretrain_snapshot" -- "${protocol[@]}"
stop_if_interrupted $?
"${runner[@]}" --methods ca-mqf --seeds 4 5 --scripts-dir "$branch_snapshot" -- "${protocol[@]}"
stop_if_interrupted $?

"$study" "$branch_snapshot" "$workdir" 8
