#!/usr/bin/env bash
# Deliverable 4's held-out choice (results/at_failure/README.md): the base (an empty memory and a new Adam, as the
# study's branches) and the lower learning rate's two candidate values on top of it, MQF and CA-MQF, teams 4 and 5,
# agent_1 + agent_2 locked (at episodes 8000 and 8001), 2000 episodes after the failure; then
# `python results/at_failure/heldout.py`.
# Usage, from the repository root:  results/at_failure/run_heldout.sh /work/snapshot /work/workdir
# (the snapshot at a commit whose team-file branches take --learning-rate). Rerun to resume.
set -u
snapshot=$1 workdir=$2
for seed in 4 5; do  # each team's branch point, as run.sh lays it out
    folder=$workdir/runs/ant__mqf__$seed
    mkdir -p "$folder"
    cp -n results/ant_study/teams/ant__mqf__$seed.pt "$folder/team.pt"
    [ -e "$folder/eval.jsonl" ] || python tools/logs.py unpack results/ant_protocol/runs/ant__mqf__$seed --out "$folder"
done
budget=(--total-episodes 10000 --eval-every 200 --eval-episodes 20 --test-episodes 500 --checkpoint-every 500)
team=(--branch-from "runs/ant__mqf__{seed}/team.pt" --at-failure empty-memory-and-optimizer)
failure=(--malfunction-mode lock --malfunction-agent agent_1 --later-malfunctions agent_2@8001)
runner=(python tools/runner.py --script iqf_mqf_ca.py --scripts-dir "$snapshot" --workdir "$workdir" --workers 2)
for remedy in base lr3e-4 lr1e-4; do  # the base's Adam: 1e-3, the source's
    case $remedy in
        base) extra=() ;;
        lr3e-4) extra=(--learning-rate 3e-4) ;;
        lr1e-4) extra=(--learning-rate 1e-4) ;;
    esac
    "${runner[@]}" --seeds 4 5 --grid algo=mqf,ca-mqf --name-prefix "heldout-$remedy-lock-agent_1+agent_2" -- \
        "${team[@]}" "${failure[@]}" "${extra[@]}" "${budget[@]}"
    rc=$?; [ $rc -eq 130 ] && exit $rc
done
